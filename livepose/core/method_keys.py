"""A method node's keys checked against the method's own yaml: a misspelt ``+method.<key>`` is an error.

WHY: Hydra lets ``+method.voxel_sise=0.02`` add a key; the method's ``build()`` reads the
keys it knows and the misspelt one would be ignored, so the user believes a setting took
effect that did not. Until methods declare typed configs, the reference is the method's
packaged yaml (``method/<name>.yaml`` on the config search path: livepose's own configs
and every plugin's ``register_config_dirs``): the node's top-level keys must be the
yaml's. Nested nodes (``method.model``, ``method.train``) are the method's to check (the
learned methods check their network fields themselves). A method without a yaml is not
checked (there is nothing to compare with).
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path
from typing import Any, Optional

from livepose.core.validation import check_keys, plain_node

__all__ = ["method_yaml", "check_method_keys"]

_NOT_KEYS = ("defaults",)


def _search_dirs() -> list[Path]:
    """livepose's config folder, then the plugins' config folders (Hydra search-path entries)."""
    from livepose.core.plugins import config_dirs

    dirs = [Path(__file__).resolve().parent.parent / "configs"]
    for entry in config_dirs():
        if entry.startswith("pkg://"):
            try:
                dirs.append(Path(str(importlib.resources.files(entry[len("pkg://"):].replace("/", ".")))))
            except (ModuleNotFoundError, TypeError, ValueError):
                continue
        else:
            dirs.append(Path(entry[len("file://"):] if entry.startswith("file://") else entry))
    return dirs


def method_yaml(name: str) -> Optional[Path]:
    """The first ``method/<name>.yaml`` on the search path, or None."""
    for d in _search_dirs():
        candidate = d / "method" / f"{name}.yaml"
        if candidate.is_file():
            return candidate
    return None


def check_method_keys(node: Any) -> None:
    """ConfigError naming the method node's keys that its yaml does not have, listing the valid ones."""
    from omegaconf import OmegaConf

    raw = plain_node(node)
    name = raw.get("name")
    if not isinstance(name, str):
        return
    path = method_yaml(name)
    if path is None:
        return
    reference = OmegaConf.to_container(OmegaConf.load(path), resolve=False)
    if not isinstance(reference, dict):
        return
    valid = [str(k) for k in reference if k not in _NOT_KEYS]
    check_keys({k: v for k, v in raw.items() if k not in _NOT_KEYS}, valid, f"method={name} (keys of {path.name})")
