"""Pose streams (``posestream=``). Filled in by the pose-stream issue."""

from __future__ import annotations

from livepose.core.posestream.stream import PoseStream

__all__ = ["PoseStream", "posestream_specs"]


def posestream_specs() -> list:
    return []
