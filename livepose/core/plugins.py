"""Plugin discovery and the registries built from it.

Sequence (after datasette): make the manager, add the hookspecs, optionally trace hook
calls (``LIVEPOSE_TRACE_PLUGINS=1``), load the ``livepose`` entry-point group (bundled
plugins included), then the modules named in ``LIVEPOSE_PLUGINS``, and finally
``check_pending()`` so that a misspelled hook name fails loudly.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import os
import sys
from dataclasses import dataclass
from typing import Any, Iterable, Optional

import pluggy

from livepose.core import hookspecs
from livepose.core.errors import DuplicateNameError, PluginError, UnknownNameError

ENTRY_POINT_GROUP = "livepose"

_pm: Optional[pluggy.PluginManager] = None
#: what each registry hook returned, per kind (and the config dirs), built once per manager
_cache: dict[str, Any] = {}


def _make_manager() -> pluggy.PluginManager:
    pm = pluggy.PluginManager("livepose")
    pm.add_hookspecs(hookspecs)
    if os.environ.get("LIVEPOSE_TRACE_PLUGINS"):
        def before(hook_name, hook_impls, kwargs):  # noqa: ANN001
            print(f"[livepose] hook {hook_name} -> {[i.plugin_name for i in hook_impls]}", file=sys.stderr)

        def after(outcome, hook_name, hook_impls, kwargs):  # noqa: ANN001
            pass

        pm.add_hookcall_monitoring(before, after)
    pm.load_setuptools_entrypoints(ENTRY_POINT_GROUP)
    for name in filter(None, (s.strip() for s in os.environ.get("LIVEPOSE_PLUGINS", "").split(","))):
        if pm.get_plugin(name) is None:
            try:
                module = importlib.import_module(name)
            except ImportError as exc:
                raise PluginError(f"LIVEPOSE_PLUGINS names {name!r}, which cannot be imported: {exc}") from exc
            pm.register(module, name=name)
    pm.check_pending()
    return pm


def get_plugin_manager() -> pluggy.PluginManager:
    """The process-wide plugin manager, built on first use."""
    global _pm
    if _pm is None:
        _pm = _make_manager()
    return _pm


def reset_plugin_manager() -> None:
    """Forget the manager so the next lookup rediscovers plugins (tests use this)."""
    global _pm
    _pm = None
    _cache.clear()


def register_plugin(plugin: Any, name: Optional[str] = None) -> str:
    """Register a plugin object or module in this process (tests, notebooks)."""
    pm = get_plugin_manager()
    registered = pm.register(plugin, name=name)
    pm.check_pending()
    _cache.clear()
    return registered


def unregister_plugin(name: str) -> None:
    pm = get_plugin_manager()
    plugin = pm.get_plugin(name)
    if plugin is not None:
        pm.unregister(plugin)
        _cache.clear()


# ----------------------------------------------------------------------------- registries

_KINDS = {
    "method": "register_methods",
    "dataset": "register_datasets",
    "posestream": "register_posestreams",
    "strategy": "register_strategies",
}


@dataclass(frozen=True)
class Registered:
    spec: Any
    plugin: str


def _plugin_name(pm: pluggy.PluginManager, plugin: Any) -> str:
    return pm.get_name(plugin) or repr(plugin)


def _results_by_plugin(hook_name: str) -> list[tuple[str, Any]]:
    """``(plugin name, result)`` of every implementation of ``hook_name``, in registration order.

    Each implementation is called once per manager, through pluggy's hook caller (a subset
    holding only its plugin), so ``LIVEPOSE_TRACE_PLUGINS`` and any hook monitor see the
    call and the result keeps its owner for messages. Later lookups use the cache.
    """
    key = f"hook:{hook_name}"
    if key not in _cache:
        _cache[key] = _call_each(hook_name)
    return _cache[key]


def _call_each(hook_name: str, **kwargs: Any) -> list[tuple[str, Any]]:
    """Call every implementation of ``hook_name`` through pluggy (traced), one plugin at a time,
    in registration order; ``(plugin name, result)`` pairs, so results keep their owner."""
    pm = get_plugin_manager()
    plugins = pm.get_plugins()
    out = []
    for impl in reversed(getattr(pm.hook, hook_name).get_hookimpls()):  # registration order
        others = [p for p in plugins if p is not impl.plugin]
        results = pm.subset_hook_caller(hook_name, remove_plugins=others)(**kwargs)
        out.append((_plugin_name(pm, impl.plugin), results[0] if results else None))
    return out


def registry(kind: str) -> dict[str, Registered]:
    """Every registered spec of ``kind`` (method, dataset, posestream, strategy) by name.

    The hooks run once per process (:func:`_results_by_plugin`); the registry is cached.
    Raises :class:`DuplicateNameError` naming both plugins when two claim one name.
    """
    key = f"registry:{kind}"
    if key in _cache:
        return dict(_cache[key])
    hook_name = _KINDS[kind]
    out: dict[str, Registered] = {}
    for owner, specs in _results_by_plugin(hook_name):
        for spec in specs or []:
            name = getattr(spec, "name", None)
            if not isinstance(name, str):
                raise PluginError(f"plugin {owner!r}: {hook_name} returned {spec!r}, which has no 'name'")
            if name in out:
                raise DuplicateNameError(
                    f"{kind} {name!r} is registered by two plugins: {out[name].plugin!r} and {owner!r}; "
                    f"uninstall one of them or rename its {kind}"
                )
            out[name] = Registered(spec, owner)
    _cache[key] = out
    return dict(out)


def get(kind: str, name: str) -> Any:
    """The spec of ``kind`` called ``name``; an unknown name lists the installed ones."""
    reg = registry(kind)
    if name not in reg:
        installed = ", ".join(sorted(reg)) or "(none)"
        plural = {"strategy": "strategies"}.get(kind, kind + "s")
        raise UnknownNameError(f"unknown {kind} {name!r}; installed {plural}: {installed}")
    return reg[name].spec


def get_method(name: str):
    return get("method", name)


def get_dataset(name: str):
    return get("dataset", name)


def get_posestream(name: str):
    return get("posestream", name)


def get_strategy(name: str):
    return get("strategy", name)


def plugin_run_callbacks(cfg: Any) -> list[Any]:
    """The RunCallback objects every plugin's ``run_callbacks(cfg)`` returns (called per run, not cached)."""
    from livepose.core.callbacks import RunCallback

    out: list[Any] = []
    for owner, result in _call_each("run_callbacks", cfg=cfg):
        for cb in result or []:
            if not isinstance(cb, RunCallback):
                raise PluginError(f"plugin {owner!r}: run_callbacks returned {type(cb).__name__}, "
                                  "expected livepose.RunCallback objects")
            out.append(cb)
    return out


def config_dirs() -> list[str]:
    """Hydra search-path entries contributed by plugins (``register_config_dirs``), hooks run once."""
    dirs: list[str] = []
    for _, result in _results_by_plugin("register_config_dirs"):
        for d in result or []:
            d = str(d)
            if d not in dirs:
                dirs.append(d)
    return dirs


def plugin_table() -> list[dict[str, Any]]:
    """One row per plugin: name, version, hooks, and what each registry got from it."""
    pm = get_plugin_manager()
    dists = {}
    for plugin, dist in pm.list_plugin_distinfo():
        dists[_plugin_name(pm, plugin)] = dist
    rows = []
    regs = {kind: registry(kind) for kind in _KINDS}
    for plugin in pm.get_plugins():
        name = _plugin_name(pm, plugin)
        dist = dists.get(name)
        version = getattr(dist, "version", None)
        if version is None:
            version = getattr(plugin, "__version__", None) or _package_version()
        row = {
            "name": name,
            "version": version,
            "hooks": sorted(h.name for h in pm.get_hookcallers(plugin) or []),
        }
        for kind, reg in regs.items():
            row[{"strategy": "strategies"}.get(kind, kind + "s")] = sorted(n for n, r in reg.items() if r.plugin == name)
        rows.append(row)
    rows.sort(key=lambda r: r["name"])
    return rows


def _package_version() -> str:
    try:
        return importlib.metadata.version("livepose")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover - running from a source tree
        return "unknown"


def iter_names(kind: str) -> Iterable[str]:
    return sorted(registry(kind))
