"""The pose-stream contract: every pose estimate a SLAM system issued, in order.

An estimate is (issued_at, frame, pose): at time step ``issued_at`` the SLAM system
said that frame ``frame`` has the 4x4 camera-to-world ``pose`` (metres, OpenCV axes);
non-finite coefficients mean tracking is lost for that frame. At time t, the current
pose of frame f is the last estimate for f issued at or before t. Estimates issued at
the same time form one event.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator

import numpy as np


@dataclass
class PoseStream:
    """Arrays of M estimates, sorted by ``issued`` (stable within one issuing index).

    Attributes:
        issued: (M,) int64 time step (frame index) at which each estimate was issued.
        frame: (M,) int64 frame each estimate refers to; ``frame <= issued``.
        poses: (M, 4, 4) float64 camera-to-world estimates (NaN/inf = lost).
    """

    issued: np.ndarray
    frame: np.ndarray
    poses: np.ndarray
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.issued.shape[0])

    @property
    def n_frames(self) -> int:
        return int(self.frame.max()) + 1 if len(self) else 0

    def events(self) -> Iterator[tuple[int, dict[int, np.ndarray]]]:
        """Yield (t, {frame: pose}) for every issuing index t, in order."""
        if len(self) == 0:
            return
        bounds = np.flatnonzero(np.diff(self.issued)) + 1
        starts = np.concatenate([[0], bounds])
        ends = np.concatenate([bounds, [len(self)]])
        for s, e in zip(starts, ends):
            yield int(self.issued[s]), {int(f): self.poses[i] for i, f in zip(range(s, e), self.frame[s:e])}

    def poses_at(self, t: int, n_frames: int | None = None) -> np.ndarray:
        """(n_frames, 4, 4) current estimate of every frame at time t (NaN where none yet)."""
        n = self.n_frames if n_frames is None else n_frames
        out = np.full((n, 4, 4), np.nan)
        upto = int(np.searchsorted(self.issued, t, side="right"))
        frames = self.frame[:upto]
        # the last estimate per frame: unique over the reversed prefix finds it
        uniq, rev_idx = np.unique(frames[::-1], return_index=True)
        last = upto - 1 - rev_idx
        keep = uniq < n
        out[uniq[keep]] = self.poses[last[keep]]
        return out
