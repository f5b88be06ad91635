"""DeepVideoMVS's keyframe buffer and measurement-frame selection.

A frame becomes a keyframe when its pose is far enough (combined pose distance) from
the newest keyframe; the buffer keeps the last ``buffer_size`` keyframes. For a new
reference keyframe, the measurement frames are the buffered ones whose relative pose
is closest to an ideal stereo baseline (``optimal_t`` metres of translation,
``optimal_r`` of rotation), translations shorter than ideal being penalised 5 times
as hard (a short baseline makes the cost volume flat). Long runs of invalid poses
mean tracking was lost: the buffer is cleared and the caller resets its recurrent state.

Poses are 4x4 camera-to-world matrices (metres, OpenCV axes).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, Generic, TypeVar

import numpy as np

from livepose.core.interfaces import pose_is_valid

from .geometry import pose_distance

__all__ = ["KeyframeDecision", "KeyframeBuffer", "measurement_penalty"]

T = TypeVar("T")


class KeyframeDecision(IntEnum):
    """What :meth:`KeyframeBuffer.try_new_keyframe` decided (values as in the original)."""

    FIRST = 0  #: first keyframe: buffered, no depth can be predicted for it
    NEW = 1  #: a new keyframe: buffered, predict its depth
    TOO_CLOSE = 2  #: too close to the newest keyframe: skipped
    TRACKING_LOST = 3  #: too many invalid poses: buffer cleared, reset the recurrent state
    INVALID_EMPTY = 4  #: invalid pose after a reset (nothing left to clear)
    INVALID = 5  #: invalid pose, not (yet) counted as lost tracking


def measurement_penalty(r_measure: float, t_measure: float, optimal_t: float = 0.15, optimal_r: float = 0.0) -> float:
    """The original's selection penalty: squared rotation error + (5x if too short) squared translation error."""
    t_term = (t_measure - optimal_t) ** 2
    if t_measure < optimal_t:
        t_term *= 5.0
    return (r_measure - optimal_r) ** 2 + t_term


@dataclass
class _Entry(Generic[T]):
    pose: np.ndarray
    item: T


class KeyframeBuffer(Generic[T]):
    """The last ``buffer_size`` keyframes, each a (pose, item) pair (``item``: image, id ...).

    Args:
        buffer_size: keyframes kept (30).
        keyframe_pose_distance: combined pose distance that makes a new keyframe (0.1).
        optimal_t, optimal_r: ideal measurement baseline (0.15 m, 0).
        lost_limit: invalid poses in a row after which tracking counts as lost (30).
    """

    def __init__(self, buffer_size: int = 30, keyframe_pose_distance: float = 0.1, optimal_t: float = 0.15,
                 optimal_r: float = 0.0, lost_limit: int = 30) -> None:
        if buffer_size < 2:
            raise ValueError(f"keyframe buffer_size must be >= 2, got {buffer_size}")
        self.buffer: deque[_Entry[T]] = deque(maxlen=int(buffer_size))
        self.keyframe_pose_distance = float(keyframe_pose_distance)
        self.optimal_t = float(optimal_t)
        self.optimal_r = float(optimal_r)
        self.lost_limit = int(lost_limit)
        self.lost_counter = 0

    def __len__(self) -> int:
        return len(self.buffer)

    def try_new_keyframe(self, pose: Any, item: T) -> KeyframeDecision:
        """Offer a frame with its camera-to-world ``pose``; see :class:`KeyframeDecision`."""
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (4, 4) or not pose_is_valid(pose):
            self.lost_counter += 1
            if self.lost_counter > self.lost_limit:
                if self.buffer:
                    self.buffer.clear()
                    return KeyframeDecision.TRACKING_LOST
                return KeyframeDecision.INVALID_EMPTY
            return KeyframeDecision.INVALID
        self.lost_counter = 0
        if not self.buffer:
            self.buffer.append(_Entry(pose, item))
            return KeyframeDecision.FIRST
        combined, _, _ = pose_distance(self.buffer[-1].pose, pose)
        if combined >= self.keyframe_pose_distance:
            self.buffer.append(_Entry(pose, item))
            return KeyframeDecision.NEW
        return KeyframeDecision.TOO_CLOSE

    def best_measurement_frames(self, n: int) -> list[tuple[np.ndarray, T]]:
        """Up to ``n`` (pose, item) pairs for the newest keyframe (the reference), best penalty.

        As in the original, ``np.argpartition`` picks them, so the order is not sorted.
        """
        if not self.buffer:
            return []
        reference = self.buffer[-1].pose
        candidates = list(self.buffer)[:-1]
        n = min(int(n), len(candidates))
        if n <= 0:
            return []
        penalties = []
        for entry in candidates:
            _, r_m, t_m = pose_distance(reference, entry.pose)
            penalties.append(measurement_penalty(r_m, t_m, self.optimal_t, self.optimal_r))
        chosen = np.argpartition(np.asarray(penalties), n - 1)[:n]
        return [(candidates[i].pose, candidates[i].item) for i in chosen]

    def clear(self) -> None:
        self.buffer.clear()
        self.lost_counter = 0
