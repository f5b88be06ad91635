"""Typed method configs: a method's dataclass in Hydra's ConfigStore, checked and handed to ``build``.

WHY: method options parsed by hand in each plugin, with defaults repeated between a yaml
and the code, let a misspelt key or a wrong type through. A method that gives
``MethodSpec.config`` (a dataclass, the nerfstudio pattern) has one source of truth:

- :func:`register_method_configs` stores it as ``method/<name>`` (when no yaml of that
  name is on the search path) and ``method/<name>_schema`` (a yaml that wants to override
  defaults lists ``defaults: [<name>_schema, _self_]``); Hydra then refuses unknown keys
  (``+method.typo``) and wrong types (``method.voxel_size=abc``) while composing, naming
  the key;
- :func:`build_method` checks ranges (:func:`~livepose.core.validation.setting` metadata)
  and builds the method from an instance; a method without ``config`` gets its composed
  node, whose keys are checked against its yaml (:mod:`livepose.core.method_keys`).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from livepose.core.interfaces import MethodParts, MethodSpec, check_method_parts
from livepose.core.validation import node_from_config

__all__ = ["register_method_configs", "config_node_class", "build_method", "method_config"]

_node_classes: dict[tuple[str, type], type] = {}


def config_node_class(spec: MethodSpec) -> type:
    """The spec's config dataclass with ``name`` (the registry name) added first, for the ConfigStore.

    A ``device`` field (a method that runs on a GPU, ``MethodSpec.devices``) defaults to
    ``${device}`` in the node: ``method.device`` follows the run's (or the training's)
    ``device`` unless set; the dataclass's own default (``cpu``) serves a method built
    from a plain mapping.
    """
    key = (spec.name, spec.config)
    if key not in _node_classes:
        extra = [("name", str, dataclasses.field(default=spec.name))]
        if "device" in {f.name for f in dataclasses.fields(spec.config)}:
            extra.append(("device", str, dataclasses.field(default="${device}")))
        _node_classes[key] = dataclasses.make_dataclass(f"{spec.config.__name__}Node", extra, bases=(spec.config,))
    return _node_classes[key]


def register_method_configs() -> list[str]:
    """Store every typed method config in Hydra's ConfigStore; returns the names stored."""
    from hydra.core.config_store import ConfigStore

    from livepose.core.method_keys import method_yaml
    from livepose.core.plugins import registry

    store = ConfigStore.instance()
    _forget_stale_nodes(store, set(registry("method")))
    stored = []
    for name, reg in registry("method").items():
        spec = reg.spec
        if spec.config is None:
            continue
        node = config_node_class(spec)
        store.store(group="method", name=f"{name}_schema", node=node, provider=f"livepose-plugin:{reg.plugin}")
        stored.append(f"{name}_schema")
        if method_yaml(name) is None:
            store.store(group="method", name=name, node=node, provider=f"livepose-plugin:{reg.plugin}")
            stored.append(name)
    return stored


def _forget_stale_nodes(store: Any, current: set[str]) -> None:
    """Drop the ``method/*`` nodes livepose stored for methods no longer registered.

    WHY: Hydra's ConfigStore is process-wide; a plugin unregistered (a test's, a notebook's)
    would otherwise stay composable, and its classes would travel in every pickled config
    (a submitit job then fails to import the plugin's module).
    """
    group = store.repo.get("method")
    if not isinstance(group, dict):
        return
    for key in list(group):
        node = group[key]
        provider = str(getattr(node, "provider", "") or "")
        name = key.removesuffix(".yaml").removesuffix("_schema")
        if provider.startswith("livepose-plugin:") and name not in current:
            del group[key]


def method_config(spec: MethodSpec, node: Any) -> Any:
    """An instance of ``spec.config`` from the composed ``method`` node (types and ranges checked)."""
    return node_from_config(spec.config, node, "method", label=f"method={spec.name}", ignore=("name",))


def build_method(spec: MethodSpec, node: Any) -> MethodParts:
    """``spec.build`` on the checked config: an instance of ``spec.config``, or the node itself.

    Raises ConfigError naming a bad key (unknown, wrong type, out of range) and PluginError
    when the parts do not subclass the interfaces.
    """
    if spec.config is not None:
        parts = spec.build(method_config(spec, node))
    else:
        from livepose.core.method_keys import check_method_keys

        check_method_keys(node)
        parts = spec.build(node)
    if isinstance(parts, MethodParts):
        parts.info.setdefault("name", spec.name)
    return check_method_parts(parts, spec.name)
