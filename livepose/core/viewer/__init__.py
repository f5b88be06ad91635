"""Watching a run: the ``viewer`` config group and the checkpoint mesh sequence (docs/viewer.md).

A viewer is a :class:`~livepose.core.callbacks.RunCallback` like any other; the runner
builds it from ``cfg.viewer`` with :func:`make_viewer`. ``viewer=none`` (the default)
builds nothing and imports nothing; ``viewer=rerun`` imports rerun-sdk (the ``viewer``
extra) only then, in :mod:`livepose.core.viewer.rerun_viewer`.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Optional

from livepose.core.errors import ConfigError
from livepose.core.validation import node_from_config, plain_node, setting

__all__ = ["ViewerConfig", "viewer_config", "make_viewer", "VIEWER_NAMES"]

VIEWER_NAMES = ("none", "rerun")


@dataclass(frozen=True)
class ViewerConfig:
    """The ``viewer`` node (configs/viewer/*.yaml). Nothing here changes a run's result."""

    name: Literal["none", "rerun"] = setting("none", "none | rerun (needs the viewer extra: rerun-sdk)")
    save: Optional[str] = setting(None, "write the recording to this .rrd file (relative to the working directory)")
    spawn: bool = setting(False, "open rerun's native viewer (needs a display) and stream to it")
    serve: bool = setting(False, "serve a web viewer (no display needed): open http://localhost:<web_port>")
    web_port: int = setting(9090, "port of the web viewer (viewer.serve=true)", ge=1, le=65535)
    grpc_port: int = setting(9876, "port the data is streamed on (viewer.spawn / viewer.serve)", ge=1, le=65535)
    gt_mesh: bool = setting(True, "log the live ground-truth mesh at every checkpoint where it changed")
    images: bool = setting(True, "log each keyframe's image (downscaled to image_width) in its camera")
    image_width: int = setting(128, "keyframe images are decimated to at most this width (pixels)", ge=8)
    normals: Literal["uncoloured", "all", "none"] = setting(
        "uncoloured", "vertex normals (shaded surfaces) for meshes without vertex colours (the live GT) | all | none")
    trajectory_every: int = setting(10, "log the trajectory of current poses every N steps (and at every checkpoint)", ge=1)
    camera_size: float = setting(0.08, "distance of the drawn image plane from the camera centre (metres)", gt=0)


def viewer_config(node: Any) -> ViewerConfig:
    """The checked ``viewer`` node (None or a missing group: ``viewer=none``).

    Raises ConfigError for an unknown key or value, and for ``viewer=rerun`` with nowhere to
    log to (no ``save``, ``spawn`` or ``serve``).
    """
    if isinstance(node, ViewerConfig):
        return node
    raw = plain_node(node)
    name = raw.get("name", "none")
    if name not in VIEWER_NAMES:
        raise ConfigError(f"viewer={name}: unknown viewer; valid: {', '.join(VIEWER_NAMES)}")
    c = node_from_config(ViewerConfig, raw, "viewer", label=f"viewer={name}", ignore=())
    if c.name == "rerun" and not (c.save or c.spawn or c.serve):
        raise ConfigError("viewer=rerun logs nowhere: add viewer.save=FILE.rrd (a recording), viewer.spawn=true "
                          "(the native viewer, needs a display) or viewer.serve=true (a web viewer)")
    if c.save is not None:
        path = Path(os.path.expanduser(c.save))
        if path.is_dir():
            raise ConfigError(f"viewer.save={c.save}: is a folder; expected the path of a .rrd file")
    return c


def _has_display() -> bool:
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def make_viewer(node: Any) -> list:
    """The viewer callbacks of a ``viewer`` node: [] for ``none``, [RerunViewer] for ``rerun``.

    Building has no side effect (no file, no server, no window): that happens when the run
    starts (``on_run_start``), so a run that is skipped or refused leaves nothing behind.
    """
    c = viewer_config(node)
    if c.name == "none":
        return []
    if c.spawn and not _has_display():
        raise ConfigError("viewer.spawn=true needs a display (DISPLAY and WAYLAND_DISPLAY are unset); use "
                          "viewer.serve=true for a web viewer on a port, or viewer.save=FILE.rrd for a recording")
    try:
        import rerun  # noqa: F401  (the optional dependency: fail here, before any data is read)
    except ImportError:
        raise ConfigError("viewer=rerun needs rerun-sdk, the `viewer` extra: pip install 'livepose[viewer]' "
                          "(rerun-sdk==0.46.1)") from None
    from livepose.core.viewer.rerun_viewer import RerunViewer

    return [RerunViewer(c)]
