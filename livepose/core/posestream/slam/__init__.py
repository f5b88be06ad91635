"""``posestream=slam``: an online RGB-D SLAM in the loop (see docs/slam.md).

BundleFusion's structure on a CPU: frame-to-frame tracking (ORB features, a RANSAC rigid
fit on the back-projected points, Open3D dense RGB-D odometry refining it), chunks
optimised locally, keyframes matched against bounded candidate sets for loop closure, a
global pose graph with robust, prunable loop edges re-solved at every chunk, and every
frame whose pose moved re-issued. It needs OpenCV: ``pip install 'livepose[slam]'``;
nothing here imports it until a SLAM stream is made.
"""

from __future__ import annotations

from typing import Any

__all__ = ["make_slam"]


def make_slam(cfg: Any, dataset: Any):
    """The ``slam`` pose-stream factory (a :class:`~livepose.core.posestream.slam.stream.SlamStream`)."""
    from livepose.core.posestream.slam.stream import make_slam as _make

    return _make(cfg, dataset)
