"""A method node's keys are its yaml's: a misspelt ``+method.<key>`` is refused naming it (issue 16.7).

Every bundled method now has a typed config (``MethodSpec.config``) and no yaml; the yaml
check stays for a plugin that ships one, tested here with a yaml on a temporary search path.
"""

from __future__ import annotations

import pytest

from livepose.core.config import compose
from livepose.core.errors import ConfigError
from livepose.core.method_keys import check_method_keys, method_yaml
from livepose.core.plugins import get_method
from livepose.core.runner import run_online

BUNDLED = ("rgbd", "deepvideomvs", "atlas", "neuralrecon")


@pytest.fixture
def yaml_method(tmp_path, monkeypatch):
    """``method/toy_yaml.yaml`` on the search path, as a plugin's config folder would put it."""
    import livepose.core.method_keys as method_keys

    (tmp_path / "method").mkdir()
    (tmp_path / "method" / "toy_yaml.yaml").write_text(
        "name: toy_yaml\nvoxel_size: 0.04\nblock_size: 8\ncontext_blocks: 1\nmodel: {width: 4}\n")
    monkeypatch.setattr(method_keys, "_search_dirs", lambda: [tmp_path])
    return "toy_yaml"


@pytest.mark.parametrize("name", BUNDLED)
def test_every_bundled_method_has_a_typed_config_and_no_yaml(name):
    assert get_method(name).config is not None and method_yaml(name) is None
    assert compose("run", [f"method={name}"]).method.name == name


def test_a_yaml_methods_defaults_pass_and_a_misspelt_key_is_refused_naming_it(yaml_method):
    assert method_yaml(yaml_method).name == "toy_yaml.yaml"
    check_method_keys({"name": yaml_method, "voxel_size": 0.02, "block_size": 8})
    with pytest.raises(ConfigError, match=r"method=toy_yaml .*unknown key voxel_sise; valid keys: .*name"):
        check_method_keys({"name": yaml_method, "voxel_sise": 0.02})


def test_several_unknown_keys_are_all_named(yaml_method):
    with pytest.raises(ConfigError, match="unknown keys colour, trunc; valid keys: block_size, context_blocks"):
        check_method_keys({"name": yaml_method, "colour": False, "trunc": 4})


def test_a_typed_config_names_several_unknown_keys_the_same_way():
    from livepose.core.method_config import method_config

    cfg = compose("run", ["method=atlas", "+method.colour=false", "+method.trunc=4"])
    with pytest.raises(ConfigError, match="unknown keys colour, trunc; valid keys: block_size, context_blocks"):
        method_config(get_method("atlas"), cfg.method)


def test_nested_nodes_stay_the_methods_own_check(yaml_method):
    """method.model.<field> is checked by the method itself (its network config), not against the yaml."""
    check_method_keys({"name": yaml_method, "model": {"n_voxx": 32}})  # top level fine


def test_a_method_without_a_yaml_is_not_checked():
    check_method_keys({"name": "no_such_method_yaml", "anything": 1})


def test_run_online_refuses_before_any_output(tmp_path):
    cfg = compose("run", ["+method.voxel_sise=0.02", "max_frames=5"])
    with pytest.raises(ConfigError, match="voxel_sise"):
        run_online(cfg, tmp_path / "run")
    assert not (tmp_path / "run" / "metrics.json").exists()
