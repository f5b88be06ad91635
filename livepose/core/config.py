"""Hydra glue: compose livepose's configs (plus plugins' folders) from any subcommand."""

from __future__ import annotations

import sys
from typing import Any, Callable, Optional, Sequence

from omegaconf import DictConfig, OmegaConf

CONFIG_MODULE = "livepose.configs"
VERSION_BASE = "1.3"


def _searchpath_override(overrides: Sequence[str]) -> list[str]:
    from livepose.core.plugins import config_dirs

    dirs = config_dirs()
    if not dirs or any(o.startswith("hydra.searchpath") for o in overrides):
        return list(overrides)
    return [*overrides, "hydra.searchpath=[" + ",".join(dirs) + "]"]


def compose(config_name: str = "run", overrides: Sequence[str] = ()) -> DictConfig:
    """Compose ``config_name`` with hydra overrides, outside of ``@hydra.main``.

    Used by tests and by subcommands that need no run directory (``bench``, ``posestream``).
    """
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_module(config_module=CONFIG_MODULE, version_base=VERSION_BASE):
        cfg = hydra_compose(config_name=config_name, overrides=_searchpath_override(overrides), return_hydra_config=False)
    return cfg


def hydra_app(config_name: str, task: Callable[[DictConfig], Any], argv: Sequence[str], prog: str) -> Any:
    """Run ``task`` under ``@hydra.main`` with ``argv`` (overrides, ``-m``, ``--cfg`` ...).

    This gives every hydra feature (run dirs, multirun, sweepers, launchers, logging).
    """
    import hydra

    old_argv = sys.argv
    sys.argv = [prog, *_searchpath_override(list(argv))]
    try:
        decorated = hydra.main(config_path="pkg://" + CONFIG_MODULE, config_name=config_name, version_base=VERSION_BASE)(task)
        return decorated()
    finally:
        sys.argv = old_argv


def to_plain(node: Any) -> Any:
    """An OmegaConf node as plain dicts/lists (resolved); anything else unchanged."""
    if isinstance(node, DictConfig) or OmegaConf.is_config(node):
        return OmegaConf.to_container(node, resolve=True)
    return node


def get(cfg: Any, key: str, default: Optional[Any] = None) -> Any:
    """``cfg.key`` for dicts and DictConfigs alike, with a default."""
    if cfg is None:
        return default
    if isinstance(cfg, DictConfig):
        return OmegaConf.select(cfg, key, default=default)
    cur = cfg
    for part in key.split("."):
        if not isinstance(cur, dict) or part not in cur:
            return default
        cur = cur[part]
    return cur
