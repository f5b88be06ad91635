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
