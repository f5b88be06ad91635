"""Every method x strategy pair composes; strategy/filter configs match the code."""

from __future__ import annotations

from pathlib import Path

import pytest
from omegaconf import OmegaConf

import livepose.configs
from livepose.core import plugins
from livepose.core.config import compose
from livepose.core.scheduler import FilterConfig

CONFIGS = Path(livepose.configs.__file__).parent
# yaml files, plus the methods whose typed config is their ConfigStore node (MethodSpec.config: every bundled one)
METHOD_CONFIGS = sorted({p.stem for p in (CONFIGS / "method").glob("*.yaml")}
                        | {name for name, reg in plugins.registry("method").items() if reg.spec.config is not None})
STRATEGY_CONFIGS = sorted(p.stem for p in (CONFIGS / "strategy").glob("*.yaml"))
FILTER_CONFIGS = sorted(p.stem for p in (CONFIGS / "filter").glob("*.yaml"))


def test_the_four_strategies_have_configs_and_registrations():
    assert {"no_updates", "reintegrate", "deintegrate", "from_scratch"} <= set(STRATEGY_CONFIGS)
    assert set(STRATEGY_CONFIGS) == set(plugins.registry("strategy"))
    for name in STRATEGY_CONFIGS:
        assert OmegaConf.load(CONFIGS / "strategy" / f"{name}.yaml").name == name


@pytest.mark.parametrize("method", METHOD_CONFIGS)
@pytest.mark.parametrize("strategy", STRATEGY_CONFIGS)
def test_every_method_strategy_pair_composes(method, strategy):
    cfg = compose("run", [f"method={method}", f"strategy={strategy}"])
    assert cfg.strategy.name == strategy
    assert cfg.method.name  # the registry name the runner looks up
    assert {"dataset", "posestream", "method", "strategy", "filter", "eval"} <= set(cfg)
    FilterConfig.from_cfg(cfg.filter)


def test_rgbd_config_names_the_registered_method():
    assert not (CONFIGS / "method" / "rgbd.yaml").exists()  # its dataclass is the config (no yaml)
    spec = plugins.get_method("rgbd")
    assert spec.config is not None and compose("run", ["method=rgbd"]).method.name == "rgbd"


@pytest.mark.parametrize("name", FILTER_CONFIGS)
def test_filter_configs_are_valid(name):
    f = FilterConfig.from_cfg(compose("run", [f"filter={name}"]).filter)
    if name == "default":
        assert f == FilterConfig()  # the yaml and the dataclass agree on the paper's settings


def test_a_missing_local_file_is_fine():
    if (CONFIGS / "local" / "default.yaml").exists():
        pytest.skip("this checkout has a machine-local configs/local/default.yaml")
    assert compose("run").filter.bundle_size == 9


def test_a_local_file_overrides_run_settings(tmp_path):
    (tmp_path / "local").mkdir()
    (tmp_path / "local" / "mine.yaml").write_text("# @package _global_\nmax_frames: 7\nfilter:\n  bundle_size: 4\n")
    cfg = compose("run", ["local=mine", f"hydra.searchpath=[file://{tmp_path}]"])
    assert cfg.max_frames == 7 and cfg.filter.bundle_size == 4


def test_the_defaults_are_the_issue_s():
    cfg = compose("run")
    assert cfg.dataset.name == "synthetic" and cfg.posestream.name == "simulated"
    assert cfg.method.name == "rgbd" and cfg.strategy.name == "deintegrate"
    assert cfg.filter.bundle_size == 9 and cfg.filter.update_threshold_m == 0.45
