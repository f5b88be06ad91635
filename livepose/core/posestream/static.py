"""``posestream=static``: the ground-truth poses, each issued at its own frame, no updates."""

from __future__ import annotations

from typing import Any

import numpy as np

from livepose.core.posestream.stream import PoseStream


def static_stream(gt_poses: np.ndarray) -> PoseStream:
    """One estimate per frame f, issued at t=f, equal to its ground truth (4x4 camera-to-world).

    Frames without ground truth (non-finite) are issued as lost.
    """
    gt = np.asarray(gt_poses, dtype=np.float64).reshape(-1, 4, 4)
    idx = np.arange(gt.shape[0], dtype=np.int64)
    return PoseStream(issued=idx.copy(), frame=idx, poses=gt.copy(), meta={"name": "static"})


def make_static(cfg: Any, dataset: Any) -> PoseStream:
    return static_stream(dataset.gt_poses)
