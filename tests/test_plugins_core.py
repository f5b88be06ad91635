"""The plugin registry: discovery, duplicate names, unknown names."""

from __future__ import annotations

import types

import pytest

from livepose import MethodParts, MethodSpec, hookimpl
from livepose.core import plugins
from livepose.core.errors import DuplicateNameError, UnknownNameError


def _plugin_with_method(name: str) -> types.SimpleNamespace:
    def build(cfg):  # pragma: no cover - never built here
        raise AssertionError

    spec = MethodSpec(name=name, description="test", build=build)

    class P:
        @hookimpl
        def register_methods(self):
            return [spec]

    return P()


def test_bundled_plugins_come_from_entry_points():
    names = {row["name"] for row in plugins.plugin_table()}
    assert {"core", "rgbd", "deepvideomvs", "atlas", "neuralrecon"} <= names


def test_unknown_method_lists_installed():
    plugins.register_plugin(_plugin_with_method("toyone"), name="toy-plugin")
    with pytest.raises(UnknownNameError) as err:
        plugins.get_method("nope")
    assert "nope" in str(err.value) and "toyone" in str(err.value)


def test_duplicate_method_names_both_plugins():
    plugins.register_plugin(_plugin_with_method("twin"), name="first-plugin")
    plugins.register_plugin(_plugin_with_method("twin"), name="second-plugin")
    with pytest.raises(DuplicateNameError) as err:
        plugins.registry("method")
    assert "first-plugin" in str(err.value) and "second-plugin" in str(err.value) and "twin" in str(err.value)


def test_method_spec_rejects_bad_names():
    with pytest.raises(ValueError, match="slug"):
        MethodSpec(name="Bad Name", description="x", build=lambda cfg: None)
    with pytest.raises(ValueError, match="deintegration"):
        MethodSpec(name="ok", description="x", build=lambda cfg: None, deintegration="maybe")


def test_registry_hooks_run_once_through_pluggy_and_are_traced(monkeypatch, capsys):
    calls = []
    spec = MethodSpec(name="counted", description="test", build=lambda cfg: None)

    class Counted:
        @hookimpl
        def register_methods(self):
            calls.append(1)
            return [spec]

    monkeypatch.setenv("LIVEPOSE_TRACE_PLUGINS", "1")
    plugins.reset_plugin_manager()
    try:
        plugins.register_plugin(Counted(), name="counted-plugin")
        for _ in range(3):
            assert plugins.get_method("counted") is spec
        assert plugins.registry("method")["counted"].plugin == "counted-plugin"
        assert len(calls) == 1  # cached after the first lookup
        err = capsys.readouterr().err
        assert "hook register_methods -> ['counted-plugin']" in err  # the call went through pm.hook (traced)
        plugins.unregister_plugin("counted-plugin")
        assert "counted" not in plugins.registry("method")  # the cache follows (un)registration
    finally:
        plugins.reset_plugin_manager()


def test_a_plugins_run_callbacks_watch_a_run_and_bad_ones_are_refused(tmp_path):
    from livepose import RunCallback
    from livepose.core.config import compose
    from livepose.core.errors import PluginError
    from livepose.core.runner import run_online

    seen = []

    class Watch(RunCallback):
        def on_checkpoint(self, ctx, t, row):
            seen.append((ctx.method, t, row["fscore"]))

    class P:
        @hookimpl
        def run_callbacks(self, cfg):
            return [Watch()] if cfg.method.name == "rgbd" else []

    plugins.reset_plugin_manager()
    try:
        plugins.register_plugin(P(), name="watcher")
        cfg = compose("run", ["max_frames=40", "dataset.height=60", "dataset.width=80", "eval.trim=false", "eval.stride=4"])
        metrics = run_online(cfg, tmp_path / "run")
        assert seen and len(seen) == metrics["n_checkpoints"] and all(m == "rgbd" for m, _, _ in seen)

        class Bad:
            @hookimpl
            def run_callbacks(self, cfg):
                return [object()]

        plugins.register_plugin(Bad(), name="bad-watcher")
        with pytest.raises(PluginError, match="plugin 'bad-watcher': run_callbacks returned object, expected livepose.RunCallback"):
            run_online(cfg, tmp_path / "run2")
    finally:
        plugins.reset_plugin_manager()
