"""Hydra's own way for livepose plugins' config folders (and typed method configs) to reach Hydra.

WHY: appending ``hydra.searchpath=[...]`` to the user's arguments broke ``livepose run
key=val --cfg job`` (an override after ``--cfg``'s value) and overrode a user's own
``hydra.searchpath``. Hydra discovers this module in its ``hydra_plugins`` namespace
package and calls :class:`LiveposeSearchPathPlugin` whenever it builds a search path; it
acts only where the primary config is livepose's (``pkg://livepose.configs``), so other
Hydra apps in the same process are untouched. Importing this module must stay cheap
(Hydra imports every plugin module when it starts): livepose's registry is imported only
when a search path is built.
"""

from __future__ import annotations

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin

LIVEPOSE_CONFIGS = "livepose.configs"


class LiveposeSearchPathPlugin(SearchPathPlugin):
    """Appends every folder a livepose plugin returns from ``register_config_dirs`` and stores the
    methods' config dataclasses in Hydra's ConfigStore, whichever API composes livepose's configs."""

    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        paths = [(e.provider, e.path) for e in search_path.get_path()]
        if not any(path == LIVEPOSE_CONFIGS or path == f"pkg://{LIVEPOSE_CONFIGS}" for _, path in paths):
            return
        from livepose.core.method_config import register_method_configs
        from livepose.core.plugins import config_dirs

        register_method_configs()  # typed method configs (MethodSpec.config) as method/<name>, for any composition
        present = {path for _, path in paths}
        for entry in config_dirs():
            path, bare = _as_search_path(entry)
            if path not in present and bare not in present:
                search_path.append(provider="livepose-plugin", path=path)
                present.add(path)


def _as_search_path(entry: str) -> tuple[str, str]:
    """``(search-path string, the same without its scheme)``: a plain folder becomes ``file://``."""
    if entry.startswith(("pkg://", "file://")):
        return entry, entry.split("://", 1)[1]
    return f"file://{entry}", entry
