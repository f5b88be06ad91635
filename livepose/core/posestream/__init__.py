"""Pose streams (``posestream=``): every pose estimate a SLAM system issues, in order.

Every stream a :class:`~livepose.core.specs.PoseStreamSpec` makes for a dataset of N
frames has, for each frame f, a first estimate issued at t=f (its tracking estimate,
non-finite when lost); later estimates for f are updates.
"""

from __future__ import annotations

from typing import Any

from livepose.core.posestream.stream import PoseStream

from livepose.core.posestream.fileformat import read_posestream, write_posestream

__all__ = ["PoseStream", "posestream_specs", "make_posestream", "read_posestream", "write_posestream"]


def _make_static(cfg: Any, dataset: Any) -> PoseStream:
    from livepose.core.posestream.specs_impl import make_static

    return make_static(cfg, dataset)


def _make_livepose(cfg: Any, dataset: Any) -> PoseStream:
    from livepose.core.posestream.specs_impl import make_livepose

    return make_livepose(cfg, dataset)


def _make_simulated(cfg: Any, dataset: Any) -> PoseStream:
    from livepose.core.posestream.specs_impl import make_simulated

    return make_simulated(cfg, dataset)


def _make_trajectory(cfg: Any, dataset: Any) -> PoseStream:
    from livepose.core.posestream.trajectory import make_trajectory

    return make_trajectory(cfg, dataset)


def _make_slam(cfg: Any, dataset: Any) -> PoseStream:
    from livepose.core.posestream.slam import make_slam

    return make_slam(cfg, dataset)


def posestream_specs() -> list:
    from livepose.core.specs import PoseStreamSpec

    return [
        PoseStreamSpec("static", "ground-truth poses, each issued at its own frame, never updated", _make_static),
        PoseStreamSpec("livepose", "a LivePose pose-stream file: issued frame, frame, 3x4 camera-to-world per line", _make_livepose),
        PoseStreamSpec("trajectory", "a trajectory file (TUM: t tx ty tz qx qy qz qw, or KITTI 3x4 rows), one pose per frame, no updates", _make_trajectory),
        PoseStreamSpec("simulated", "SLAM simulator: smooth drift, tracking noise, slips, lost tracking, 3 Hz back-end corrections and loop closures", _make_simulated),
        PoseStreamSpec("slam", "online RGB-D SLAM (ORB + RANSAC + dense odometry, chunks, loop closures), computed as frames arrive", _make_slam),
    ]


def make_posestream(cfg: Any, dataset: Any) -> PoseStream:
    """Build the stream the composed ``posestream`` config node names (``cfg.name``)."""
    from livepose.core.config import get
    from livepose.core.errors import ConfigError
    from livepose.core.plugins import get_posestream

    name = get(cfg, "name")
    if not name:
        raise ConfigError("posestream.name is missing: pick one with posestream=<name>")
    return get_posestream(str(name)).make(cfg, dataset)
