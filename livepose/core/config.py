"""Hydra glue: compose livepose's configs from any subcommand.

Plugins' config folders (``register_config_dirs``) and typed method configs reach Hydra through the
search-path plugin ``hydra_plugins/livepose_searchpath`` (Hydra's own mechanism), never as
extra command-line overrides.
"""

from __future__ import annotations

import sys
from typing import Any, Callable, Optional, Sequence

from omegaconf import DictConfig, OmegaConf

CONFIG_MODULE = "livepose.configs"
VERSION_BASE = "1.3"


def scene_label(dataset: Any) -> str:
    """A short folder-safe name of the scene a ``dataset`` node selects, for sweep folders and job names.

    ``dataset.scene`` when set, else the last folder of ``dataset.root``; the synthetic
    rooms are ``room<scene>`` (``_seed<seed>`` added for another seed). Config files use it
    as ``${livepose_scene:${dataset}}`` (experiment/*.yaml, hydra/launcher/*.yaml).
    """
    import os
    import re

    node = dataset if isinstance(dataset, dict) else (OmegaConf.to_container(dataset, resolve=True)
                                                      if OmegaConf.is_config(dataset) else {})
    scene, root = node.get("scene"), node.get("root")
    if node.get("name") == "synthetic":
        label = f"room{scene}" + (f"_seed{node['seed']}" if node.get("seed") not in (None, 0) else "")
    elif scene not in (None, ""):
        label = str(scene)
    elif root not in (None, "", "???"):
        label = os.path.basename(os.path.normpath(str(root))) or "scene"
    else:
        label = "scene"
    return re.sub(r"[^A-Za-z0-9._+-]+", "-", label)


if not OmegaConf.has_resolver("livepose_scene"):
    OmegaConf.register_new_resolver("livepose_scene", scene_label)


def compose(config_name: str = "run", overrides: Sequence[str] = ()) -> DictConfig:
    """Compose ``config_name`` with hydra overrides, outside of ``@hydra.main``.

    Used by tests and by subcommands that need no run directory (``bench``, ``posestream``).
    A malformed override or an unknown config option is a ``ConfigError`` with hydra's message.
    """
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    from livepose.core.errors import ConfigError

    GlobalHydra.instance().clear()
    try:
        with initialize_config_module(config_module=CONFIG_MODULE, version_base=VERSION_BASE):
            cfg = hydra_compose(config_name=config_name, overrides=list(overrides), return_hydra_config=False)
    except (HydraException, OmegaConfBaseException) as exc:
        raise ConfigError(f"overrides {list(overrides)}: {str(exc).strip()}") from None
    return cfg


def hydra_app(config_name: str, task: Callable[[DictConfig], Any], argv: Sequence[str], prog: str) -> Any:
    """Run ``task`` under ``@hydra.main`` with ``argv`` (overrides, ``-m``, ``--cfg`` ...).

    This gives every hydra feature (run dirs, multirun, sweepers, launchers, logging).

    Hydra's own failures (a malformed override, an output folder it cannot create) are
    raised as ``ConfigError`` / ``OutputError`` with hydra's message instead of hydra's
    printed traceback: ``HYDRA_FULL_ERROR`` is set for the call so that they reach here.
    """
    import os

    import hydra
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    from livepose.core.errors import ConfigError, OutputError

    if any(a in ("-sc", "--shell-completion") for a in argv):
        prog = prog.split()[0]  # the completion script is registered for, and calls, the program itself
    old_argv, old_full = sys.argv, os.environ.get("HYDRA_FULL_ERROR")
    sys.argv = [prog, *argv]
    os.environ["HYDRA_FULL_ERROR"] = "1"
    try:
        decorated = hydra.main(config_path="pkg://" + CONFIG_MODULE, config_name=config_name, version_base=VERSION_BASE)(task)
        return decorated()
    except (HydraException, OmegaConfBaseException) as exc:
        cause = exc.__cause__
        text = str(exc).strip() + (f" ({str(cause).strip()})" if isinstance(cause, OmegaConfBaseException) else "")
        if "hydra/launcher/" in text and ("Could not find" in text or "Could not load" in text):
            text = ("a hydra launcher is not installed: `pip install 'livepose[cluster]'` brings joblib, "
                    "submitit_local / submitit_slurm and ray (docs/running_the_benchmark.md). " + text)
        raise ConfigError(text) from None
    except OSError as exc:
        raise OutputError(f"{exc.filename or prog}: {exc.strerror or exc} (hydra could not prepare the output folder)") from None
    finally:
        sys.argv = old_argv
        if old_full is None:
            os.environ.pop("HYDRA_FULL_ERROR", None)
        else:
            os.environ["HYDRA_FULL_ERROR"] = old_full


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
