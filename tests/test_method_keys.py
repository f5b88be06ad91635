"""A method node's keys are its yaml's: a misspelt ``+method.<key>`` is refused naming it (issue 16.7)."""

from __future__ import annotations

import pytest

from livepose.core.config import compose
from livepose.core.errors import ConfigError
from livepose.core.method_keys import check_method_keys, method_yaml
from livepose.core.plugins import iter_names
from livepose.core.runner import run_online

BUNDLED = ("atlas",)  # the methods with a yaml (rgbd's, neuralrecon's and deepvideomvs's configs are dataclasses)


@pytest.mark.parametrize("name", BUNDLED)
def test_every_bundled_method_has_a_yaml_and_its_defaults_pass(name):
    assert name in set(iter_names("method"))
    assert method_yaml(name) is not None and method_yaml(name).name == f"{name}.yaml"
    check_method_keys(compose("run", [f"method={name}"]).method)


@pytest.mark.parametrize("name", BUNDLED)
def test_a_misspelt_key_is_refused_naming_it_and_the_valid_ones(name):
    cfg = compose("run", [f"method={name}", "+method.voxel_sise=0.02"])
    with pytest.raises(ConfigError, match=rf"method={name} .*unknown key voxel_sise; valid keys: .*name"):
        check_method_keys(cfg.method)


def test_several_unknown_keys_are_all_named():
    cfg = compose("run", ["method=atlas", "+method.colour=false", "+method.trunc=4"])
    with pytest.raises(ConfigError, match="unknown keys colour, trunc; valid keys: block_size, context_blocks"):
        check_method_keys(cfg.method)


def test_nested_nodes_stay_the_methods_own_check():
    """method.model.<field> is checked by the learned method itself (its network config)."""
    cfg = compose("run", ["method=atlas", "+method.model.n_voxx=32"])
    check_method_keys(cfg.method)  # top level fine


def test_a_method_without_a_yaml_is_not_checked():
    check_method_keys({"name": "no_such_method_yaml", "anything": 1})


def test_run_online_refuses_before_any_output(tmp_path):
    cfg = compose("run", ["+method.voxel_sise=0.02", "max_frames=5"])
    with pytest.raises(ConfigError, match="voxel_sise"):
        run_online(cfg, tmp_path / "run")
    assert not (tmp_path / "run" / "metrics.json").exists()
