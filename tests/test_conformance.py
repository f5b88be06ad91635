"""livepose.testing.check_method: every bundled method conforms, and broken methods are caught."""

from __future__ import annotations

import sys
import textwrap

import pytest

from livepose.core import plugins
from livepose.core.errors import PluginError
from livepose.testing import MethodCheckError, check_method

PLUGIN = textwrap.dedent(
    '''
    from pathlib import Path

    import numpy as np

    from livepose import Deintegrator, Integrator, MethodParts, MethodSpec, Reconstruction, hookimpl
    from livepose.core.tsdf import TSDFVolume

    KIND = "{kind}"


    class Scene(Reconstruction):
        def __init__(self):
            self.volume = TSDFVolume(voxel_size=0.08, color=False)

        def extract_mesh(self):
            return self.volume.extract_mesh()

        def state_dict(self):
            return {{"volume": self.volume.state_dict()}} if KIND != "forgetful" else {{}}

        def load_state_dict(self, state):
            if KIND != "forgetful":
                self.volume.load_state_dict(state["volume"])

        def memory_bytes(self):
            return self.volume.memory_bytes()


    class Fuse(Integrator):
        def integrate(self, scene, bundle):
            for frame, pose in zip(bundle.frames, bundle.poses):
                scene.volume.integrate(frame.depth, frame.intrinsics, pose)


    class Unfuse(Deintegrator):
        def deintegrate(self, scene, bundle):
            if KIND == "lazy":
                return  # claims exact de-integration, removes nothing
            for frame, pose in zip(bundle.frames, bundle.poses):
                scene.volume.deintegrate(frame.depth, frame.intrinsics, pose)


    class LooksLikeFuse:  # duck typing: not an Integrator
        def integrate(self, scene, bundle):
            Fuse().integrate(scene, bundle)


    def build(cfg):
        integrator = LooksLikeFuse() if KIND == "duck" else Fuse()
        return MethodParts(Scene, integrator, Unfuse())


    @hookimpl
    def register_methods():
        return [MethodSpec(name="conf_" + KIND, description="test-only", build=build, needs_depth=True)]


    @hookimpl
    def register_config_dirs():
        return [str(Path(__file__).parent / ("conf_configs_" + KIND))]
    '''
)


@pytest.fixture
def make_plugin(tmp_path, monkeypatch):
    """A plugin module of the given kind (honest, lazy, duck, forgetful), with its yaml."""
    def make(kind: str) -> str:
        module = f"conf_plugin_{kind}"
        (tmp_path / f"{module}.py").write_text(PLUGIN.format(kind=kind))
        conf = tmp_path / f"conf_configs_{kind}" / "method"
        conf.mkdir(parents=True)
        (conf / f"conf_{kind}.yaml").write_text(f"name: conf_{kind}\n")
        monkeypatch.syspath_prepend(str(tmp_path))
        monkeypatch.setenv("LIVEPOSE_PLUGINS", module)
        monkeypatch.delitem(sys.modules, module, raising=False)
        plugins.reset_plugin_manager()
        return f"conf_{kind}"

    yield make
    plugins.reset_plugin_manager()


def test_rgbd_conforms_under_every_strategy():
    report = check_method("rgbd")
    assert set(report.strategies) == {"no_updates", "reintegrate", "deintegrate", "from_scratch", "perfect_deintegrate"}
    assert "exact: integrate A, B then de-integrate B gives A" in report.passed
    assert "deintegrate ends with perfect_deintegrate's mesh" in report.passed


@pytest.mark.slow
def test_deepvideomvs_conforms_and_its_deintegration_is_exact():
    report = check_method("deepvideomvs", strategies=["deintegrate", "perfect_deintegrate"])
    assert "exact: integrate A, B then de-integrate B gives A" in report.passed
    assert "deintegrate ends with perfect_deintegrate's mesh" in report.passed


@pytest.mark.slow
def test_neuralrecon_conforms():
    report = check_method("neuralrecon", strategies=["deintegrate"])
    assert "learned: de-integration runs" in report.passed and report.strategies == ["deintegrate"]


@pytest.mark.slow
def test_atlas_is_exact_with_full_reprediction_and_the_check_sees_the_local_default_is_not():
    """Atlas's features are de-integrated exactly; re-predicting every block (the original's
    behaviour, method.reprediction=full) gives back A's mesh, the default local re-prediction of
    the changed blocks does not (issue 21.6, docs/atlas.md): the check tells the two apart."""
    report = check_method("atlas", overrides=["method.reprediction=full"], strategies=["deintegrate"])
    assert "exact: integrate A, B then de-integrate B gives A" in report.passed
    with pytest.raises(MethodCheckError, match="atlas.*deintegration='exact', but integrating A and B then de-integrating B is not A"):
        check_method("atlas", strategies=["deintegrate"])


def test_an_honest_third_party_method_passes(make_plugin):
    name = make_plugin("honest")
    report = check_method(name, strategies=["deintegrate", "perfect_deintegrate", "no_updates"])
    assert "exact: integrate A, B then de-integrate B gives A" in report.passed


def test_a_method_that_claims_exact_deintegration_but_removes_nothing_fails(make_plugin):
    name = make_plugin("lazy")
    with pytest.raises(MethodCheckError, match="conf_lazy.*deintegration='exact', but .* is not A"):
        check_method(name)


def test_parts_that_do_not_subclass_the_interfaces_are_refused_naming_the_class(make_plugin):
    name = make_plugin("duck")
    with pytest.raises(MethodCheckError, match="integrator conf_plugin_duck.LooksLikeFuse does not subclass livepose.Integrator"):
        check_method(name)
    # and a run refuses it when the session is built, not at the end
    from livepose.core.scheduler import OnlineSession

    spec = plugins.get_method(name)
    with pytest.raises(PluginError, match="LooksLikeFuse does not subclass livepose.Integrator"):
        OnlineSession(spec.build({}), "deintegrate")


def test_a_state_dict_that_loses_the_scene_fails(make_plugin):
    name = make_plugin("forgetful")
    with pytest.raises(MethodCheckError, match="state_dict\\(\\) -> load_state_dict\\(\\) .* changed the mesh"):
        check_method(name)


def test_the_pytest_plugin_gives_the_check_as_a_fixture(pytester):
    pytester.makeconftest('pytest_plugins = ["livepose.testing.pytest_plugin"]')
    pytester.makepyfile("def test_it(check_livepose_method):\n    assert check_livepose_method.__name__ == 'check_method'\n")
    assert pytester.runpytest_inprocess("-p", "no:cacheprovider").ret == 0


def test_the_public_api_exports_the_engine_the_session_and_the_callbacks():
    import livepose
    from livepose.core.callbacks import RunCallback
    from livepose.core.scheduler import OnlineSession
    from livepose.core.tsdf import TSDFVolume

    assert livepose.TSDFVolume is TSDFVolume and livepose.OnlineSession is OnlineSession
    assert livepose.RunCallback is RunCallback and callable(livepose.run_online)
    assert {"TSDFVolume", "OnlineSession", "RunCallback", "RunContext", "BundleChange", "run_online"} <= set(livepose.__all__)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        livepose.nope  # noqa: B018


TYPED_PLUGIN = textwrap.dedent(
    '''
    """A third-party method with no yaml: its options are a dataclass on MethodSpec.config."""
    from dataclasses import dataclass

    from livepose import Deintegrator, Integrator, MethodParts, MethodSpec, Reconstruction, TSDFVolume, hookimpl
    from livepose.core.validation import setting


    @dataclass
    class TypedConfig:
        voxel_size: float = setting(0.08, "metres", gt=0)
        color: bool = setting(False, "vertex colours")


    class Scene(Reconstruction):
        def __init__(self, cfg):
            self.volume = TSDFVolume(voxel_size=cfg.voxel_size, color=cfg.color)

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


    BUILT = []


    def build(cfg):
        assert isinstance(cfg, TypedConfig), cfg  # a validated instance, not a mapping
        BUILT.append(cfg)
        return MethodParts(lambda: Scene(cfg), Fuse(), Unfuse(), info={"integration": "typed TSDF"})


    @hookimpl
    def register_methods():
        return [MethodSpec(name="typed", description="test-only", build=build, needs_depth=True, config=TypedConfig)]
    '''
)


@pytest.fixture
def typed_plugin(tmp_path, monkeypatch):
    (tmp_path / "typed_plugin.py").write_text(TYPED_PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("LIVEPOSE_PLUGINS", "typed_plugin")
    monkeypatch.delitem(sys.modules, "typed_plugin", raising=False)
    plugins.reset_plugin_manager()
    yield sys.modules.get("typed_plugin") or __import__("typed_plugin")
    plugins.reset_plugin_manager()


def test_a_method_with_a_typed_config_needs_no_yaml(typed_plugin, capsys):
    from livepose.core import cli
    from livepose.core.config import compose
    from livepose.core.errors import ConfigError
    from livepose.core.method_config import build_method

    assert cli.main(["plugins"]) == 0 and "typed" in capsys.readouterr().out
    cfg = compose("run", ["method=typed", "method.voxel_size=0.1"])
    assert cfg.method.name == "typed" and cfg.method.voxel_size == 0.1 and cfg.method.color is False
    with pytest.raises(ConfigError, match="voxel_sise"):
        compose("run", ["method=typed", "method.voxel_sise=0.1"])  # Hydra refuses it while composing
    with pytest.raises(ConfigError, match="method=typed: unknown key voxel_sise; valid keys: color, voxel_size"):
        build_method(plugins.get_method("typed"), compose("run", ["method=typed", "+method.voxel_sise=0.1"]).method)
    with pytest.raises(ConfigError, match=r"method.voxel_size: expected a finite number > 0, got -1"):
        build_method(plugins.get_method("typed"), compose("run", ["method=typed", "method.voxel_size=-1"]).method)
    assert cli.main(["run", "method=typed", "method.voxel_size=0.1", "--cfg", "job"]) == 0
    assert "name: typed" in capsys.readouterr().out
    report = check_method("typed", strategies=["deintegrate", "perfect_deintegrate"])
    assert "exact: integrate A, B then de-integrate B gives A" in report.passed
    assert typed_plugin.BUILT and all(isinstance(c, typed_plugin.TypedConfig) for c in typed_plugin.BUILT)


def test_a_config_that_is_not_a_dataclass_or_has_a_name_field_is_refused():
    from dataclasses import dataclass

    from livepose import MethodSpec

    with pytest.raises(ValueError, match="config must be a dataclass type"):
        MethodSpec(name="x", description="", build=lambda c: None, config=dict)

    @dataclass
    class Named:
        name: str = "x"

    with pytest.raises(ValueError, match="must not have a 'name' field"):
        MethodSpec(name="x", description="", build=lambda c: None, config=Named)


def test_a_yaml_may_override_a_typed_configs_defaults_and_stays_typed(typed_plugin, tmp_path):
    from livepose.core.config import compose
    from livepose.core.errors import ConfigError

    conf = tmp_path / "typed_yaml" / "method"
    conf.mkdir(parents=True)
    (conf / "typed_big.yaml").write_text("defaults: [typed_schema, _self_]\nvoxel_size: 0.2\n")
    cfg = compose("run", ["method=typed_big", f"hydra.searchpath=[file://{tmp_path / 'typed_yaml'}]"])
    assert cfg.method.name == "typed" and cfg.method.voxel_size == 0.2 and cfg.method.color is False
    with pytest.raises(ConfigError, match="voxel_size"):
        compose("run", ["method=typed_big", f"hydra.searchpath=[file://{tmp_path / 'typed_yaml'}]", "method.voxel_size=abc"])


def test_run_help_lists_the_installed_methods_with_their_fields(typed_plugin, capsys):
    from livepose.core import cli

    with pytest.raises(SystemExit) as exc:  # Hydra's help exits 0 after printing
        cli.main(["run", "--help"])
    assert exc.value.code in (0, None)
    out = capsys.readouterr().out
    for name in ("rgbd", "deepvideomvs", "atlas", "neuralrecon", "typed"):
        assert f"  {name} [" in out
    assert "voxel_size (0.04): metres: TSDF voxel edge" in out  # rgbd's typed field with its doc
    assert "voxel_size (0.08): metres" in out and "exact_site_removal (False)" in out  # a plugin's, a yaml's
    assert "Powered by Hydra" in out or "override" in out.lower()  # Hydra's own help follows


def test_shell_completion_of_livepose_run(monkeypatch, capsys):
    """``eval "$(livepose run -sc install=bash)"``: the script calls ``livepose -sc query=bash`` with COMP_LINE."""
    from livepose.core import cli

    for argv in (["run", "-sc", "install=bash"], ["-sc", "install=bash"]):  # the same script either way
        assert cli.main(argv) == 0
        assert capsys.readouterr().out.rstrip().endswith("-F hydra_bash_completion livepose")
    for line, expected in (("livepose run strat", "strategy="), ("livepose run method=rgbd method.vox", "method.voxel_size="),
                           ("livepose r", "run"), ("livepose train method=atl", "method=atlas")):
        monkeypatch.setenv("COMP_LINE", line)
        assert cli.main(["-sc", "query=bash"]) == 0
        assert expected in capsys.readouterr().out.split(), line
