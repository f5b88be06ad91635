"""A plugin that is never installed: a module on sys.path named in LIVEPOSE_PLUGINS adds a
method and its config folder, and `livepose run method=<it>` runs it end to end."""

from __future__ import annotations

import json
import logging
import sys
import textwrap

import pytest

from livepose.core import cli, plugins

PLUGIN = textwrap.dedent(
    '''
    """A throwaway method: depth fused into the core TSDF, without colour."""
    from pathlib import Path

    from livepose import Deintegrator, Integrator, MethodParts, MethodSpec, Reconstruction, hookimpl
    from livepose.core.tsdf import TSDFVolume


    class Scene(Reconstruction):
        def __init__(self, voxel_size):
            self.volume = TSDFVolume(voxel_size=voxel_size, color=False)

        def extract_mesh(self):
            return self.volume.extract_mesh()

        def state_dict(self):
            return {"volume": self.volume.state_dict()}

        def load_state_dict(self, state):
            self.volume.load_state_dict(state["volume"])

        def memory_bytes(self):
            return self.volume.memory_bytes()


    class Fuse(Integrator):
        def integrate(self, scene, bundle):
            for frame, pose in zip(bundle.frames, bundle.poses):
                scene.volume.integrate(frame.depth, frame.intrinsics, pose)


    class Unfuse(Deintegrator):
        def deintegrate(self, scene, bundle):
            for frame, pose in zip(bundle.frames, bundle.poses):
                scene.volume.deintegrate(frame.depth, frame.intrinsics, pose)


    def build(cfg):
        voxel_size = float(cfg["voxel_size"])
        return MethodParts(lambda: Scene(voxel_size), Fuse(), Unfuse(), info={"integration": "throwaway TSDF"})


    @hookimpl
    def register_methods():
        return [MethodSpec(name="throwaway", description="test-only TSDF", build=build, needs_depth=True)]


    @hookimpl
    def register_config_dirs():
        return [str(Path(__file__).parent / "throwaway_configs")]
    '''
)


@pytest.fixture
def throwaway_plugin(tmp_path, monkeypatch):
    (tmp_path / "throwaway_plugin.py").write_text(PLUGIN)
    conf = tmp_path / "throwaway_configs" / "method"
    conf.mkdir(parents=True)
    (conf / "throwaway.yaml").write_text("# the throwaway plugin's method\nname: throwaway\nvoxel_size: 0.08\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("LIVEPOSE_PLUGINS", "throwaway_plugin")
    monkeypatch.delitem(sys.modules, "throwaway_plugin", raising=False)  # this test's copy, not an earlier one
    plugins.reset_plugin_manager()
    yield tmp_path
    plugins.reset_plugin_manager()


def test_the_plugin_is_listed(throwaway_plugin, capsys):
    assert cli.main(["plugins"]) == 0
    out = capsys.readouterr().out
    assert "throwaway_plugin" in out and "throwaway" in out


@pytest.mark.slow
def test_livepose_run_runs_the_throwaway_method_end_to_end(throwaway_plugin, capsys):
    run_dir = throwaway_plugin / "run"
    root = logging.getLogger()
    handlers = list(root.handlers)
    try:
        rc = cli.main(["run", "method=throwaway", f"hydra.run.dir={run_dir}", "max_frames=45", "dataset.height=120",
                       "dataset.width=160", "eval.stride=8", "eval.trim=false"])
    finally:
        root.handlers[:] = handlers  # hydra pointed the root logger at the run dir
    assert rc == 0
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["method"] == "throwaway" and metrics["integration"] == "throwaway TSDF"
    assert metrics["n_frames"] == 45 and metrics["dataset"] == "synthetic" and metrics["n_bundles_new"] >= 1 and metrics["n_checkpoints"] >= 1
    assert 0.0 < metrics["fscore"] <= 1.0
    for name in ("checkpoints.csv", "events.jsonl", "mesh_final.ply", "gt_final.ply", "livepose.log"):
        assert (run_dir / name).is_file(), name
    assert "throwaway" in capsys.readouterr().out  # the one-row table


def test_a_misspelt_key_of_the_plugins_method_is_refused(throwaway_plugin):
    """The plugin's yaml is the reference of its node's keys (core/method_keys.py)."""
    from livepose.core.config import compose
    from livepose.core.errors import ConfigError
    from livepose.core.method_keys import check_method_keys, method_yaml

    assert method_yaml("throwaway") == throwaway_plugin / "throwaway_configs" / "method" / "throwaway.yaml"
    check_method_keys(compose("run", ["method=throwaway"]).method)
    with pytest.raises(ConfigError, match=r"method=throwaway .*unknown key voxel_sise; valid keys: name, voxel_size"):
        check_method_keys(compose("run", ["method=throwaway", "+method.voxel_sise=0.02"]).method)


def test_cfg_job_works_with_overrides_when_a_plugin_ships_configs(throwaway_plugin, capsys):
    """The plugin's folder joins the search path through Hydra's SearchPathPlugin, not appended overrides."""
    assert cli.main(["run", "method=throwaway", "method.voxel_size=0.1", "--cfg", "job"]) == 0
    out = capsys.readouterr().out
    assert "name: throwaway" in out and "voxel_size: 0.1" in out and "searchpath" not in out


def test_the_search_path_plugin_is_found_by_hydra_and_adds_the_folder(throwaway_plugin):
    from hydra.core.plugins import Plugins
    from hydra.plugins.search_path_plugin import SearchPathPlugin

    found = [p.__name__ for p in Plugins.instance().discover(SearchPathPlugin)]
    assert "LiveposeSearchPathPlugin" in found
    from livepose.core.config import compose

    assert compose("run", ["method=throwaway"]).method.voxel_size == 0.08  # found through the plugin's folder
