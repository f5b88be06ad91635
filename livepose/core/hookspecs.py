"""The livepose plugin hooks (pluggy project name ``livepose``).

Plugins implement these with ``@livepose.hookimpl`` and are found through the
``livepose`` entry-point group (bundled plugins use the same group, see
``pyproject.toml``), or listed in the ``LIVEPOSE_PLUGINS`` environment variable as
importable module names (comma separated), which is handy for a local plugin.

The ``register_*`` hooks are *discovery* hooks: they fire once, the first time the
registry is consulted in a process (``livepose plugins``, the start of ``livepose run``),
before any data is read or any frame is integrated. ``run_callbacks`` fires once per run.
Every implementation's results are collected; none of them is ``firstresult``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import pluggy

if TYPE_CHECKING:  # pragma: no cover
    from typing import Any

    from livepose.core.callbacks import RunCallback
    from livepose.core.specs import DatasetSpec, MethodSpec, PoseStreamSpec, StrategySpec

hookspec = pluggy.HookspecMarker("livepose")
hookimpl = pluggy.HookimplMarker("livepose")

# ----------------------------------------------------------------------------- discovery


@hookspec
def register_methods() -> "list[MethodSpec]":
    """Return the reconstruction methods this plugin provides.

    :return: a list of :class:`livepose.core.specs.MethodSpec`; their ``name`` is what
        ``method=`` selects. Two plugins returning the same name is an error that names
        both plugins.

    Fires once per process, when the method registry is first built.
    """


@hookspec
def register_datasets() -> "list[DatasetSpec]":
    """Return the dataset readers this plugin provides.

    :return: a list of :class:`livepose.core.specs.DatasetSpec`; ``dataset.name`` selects one.

    Fires once per process, when the dataset registry is first built.
    """


@hookspec
def register_posestreams() -> "list[PoseStreamSpec]":
    """Return the pose-stream sources this plugin provides.

    :return: a list of :class:`livepose.core.specs.PoseStreamSpec`; ``posestream.name`` selects one.

    Fires once per process, when the pose-stream registry is first built.
    """


@hookspec
def register_strategies() -> "list[StrategySpec]":
    """Return the pose-update strategies this plugin provides.

    :return: a list of :class:`livepose.core.specs.StrategySpec`; ``strategy.name`` selects one.

    Fires once per process, when the strategy registry is first built.
    """


@hookspec
def register_config_dirs() -> "list[str]":
    """Return folders of hydra config files this plugin ships.

    Each folder is added to hydra's search path, so a plugin's ``method/<name>.yaml``
    (or ``dataset/``, ``strategy/`` ... files) can be selected like a bundled one.

    :return: a list of absolute paths or ``pkg://`` URLs.

    Fires once per hydra command (``run``, ``train``, ``bench`` ...), before the
    config is composed.
    """


# ----------------------------------------------------------------------------- per run


@hookspec
def run_callbacks(cfg: "Any") -> "list[RunCallback]":
    """Return run callbacks (``livepose.RunCallback`` objects) to watch this run, or ``[]``.

    ``cfg`` is the composed run config: a plugin decides from it whether to watch (e.g. a
    logger that only acts when its own ``+mylogger.enabled=true`` key is set). The callbacks
    see every step, checkpoint and update as the viewer does (docs/architecture.md); what
    they raise stops the run, so one that must never stop it catches its own errors.

    :return: a list of RunCallback objects (may be empty).

    Fires once per ``livepose run`` job, after the run folder is checked and before any
    data is read; results are not cached (each run gets new callbacks).
    """
