"""Pose streams computed while the frames arrive (a SLAM system in the loop).

A spec's ``make`` may return an :class:`OnlinePoseStream` instead of a precomputed
:class:`~livepose.core.posestream.stream.PoseStream`. ``livepose run`` then calls
:meth:`OnlinePoseStream.step` once per time step, so the scheduler sees each estimate at
the step it is issued and nothing is computed ahead of the frames. Everything else that
reads a stream as arrays (``issued``, ``frame``, ``poses``, ``events()``, writing a file,
training) gets the whole stream: reading them runs the stream to its last frame first.
"""

from __future__ import annotations

import abc
from typing import Any, Callable, Optional

import numpy as np

from livepose.core.posestream.stream import PoseStream

__all__ = ["OnlinePoseStream", "TransformedOnlineStream", "OnlineEstimates"]


class OnlinePoseStream(PoseStream):
    """A stream for a dataset of ``n_frames`` frames whose estimates are made at each step.

    Subclasses implement :meth:`_compute`; :meth:`step` memoises it and keeps the order
    (asking for step t first computes every earlier step, as a resumed run does).

    Args:
        n_frames: the dataset's frame count (steps 0 .. n_frames - 1).
        meta: the stream's description (written to stream files' headers).
    """

    def __init__(self, n_frames: int, meta: Optional[dict] = None):  # noqa: D107 - not the dataclass init
        self._n_total = int(n_frames)
        self.meta = dict(meta or {})
        self._steps: list[dict[int, np.ndarray]] = []
        self._arrays: Optional[PoseStream] = None

    # ------------------------------------------------------------------ the online side

    @abc.abstractmethod
    def _compute(self, t: int) -> dict[int, np.ndarray]:
        """The estimates issued at step t ({frame: 4x4}, frame t's own first); called once
        per t, in order 0, 1, 2, ..."""

    def step(self, t: int) -> dict[int, np.ndarray]:
        """The estimates issued at time step ``t`` ({frame: 4x4 camera-to-world})."""
        t = int(t)
        if not 0 <= t < self._n_total:
            raise IndexError(f"pose stream: step {t} out of range 0..{self._n_total - 1}")
        while len(self._steps) <= t:
            k = len(self._steps)
            est = self._compute(k)
            self._steps.append({int(f): np.asarray(p, dtype=np.float64) for f, p in est.items()})
            if k == self._n_total - 1:
                self._completed()
        return self._steps[t]

    def _completed(self) -> None:
        """Called once, right after the last step was computed (e.g. to store the stream)."""

    @property
    def n_frames(self) -> int:
        """The dataset's frame count: the stream has an estimate for each frame once run to the end."""
        return self._n_total

    @property
    def steps_done(self) -> int:
        """How many time steps have been computed."""
        return len(self._steps)

    def run(self, upto: Optional[int] = None, on_step: Optional[Callable[[int], None]] = None) -> PoseStream:
        """Compute every step below ``upto`` (default: all); ``on_step(t)`` after each.

        Returns the estimates issued so far as a plain :class:`PoseStream`.
        """
        n = self._n_total if upto is None else min(int(upto), self._n_total)
        for t in range(n):
            self.step(t)
            if on_step is not None:
                on_step(t)
        return self.issued_so_far()

    def issued_so_far(self) -> PoseStream:
        """The estimates of the steps computed so far, as a plain PoseStream."""
        issued, frame, poses = [], [], []
        for t, est in enumerate(self._steps):
            for f, p in est.items():
                issued.append(t)
                frame.append(f)
                poses.append(p)
        return PoseStream(
            issued=np.asarray(issued, dtype=np.int64), frame=np.asarray(frame, dtype=np.int64),
            poses=np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4), meta=dict(self.meta),
        )

    def transformed(self, T: np.ndarray, **meta: Any) -> "TransformedOnlineStream":
        """The same stream with every estimate left-multiplied by the (4, 4) world transform T."""
        return TransformedOnlineStream(self, T, meta)

    # ------------------------------------------------------------------ the array side (runs to the end)

    def _complete(self) -> PoseStream:
        if self._arrays is None or self._arrays_at != self._n_total:
            self._arrays = self.run()
            self._arrays_at = self._n_total
        return self._arrays

    _arrays_at = -1

    @property  # type: ignore[override]
    def issued(self) -> np.ndarray:
        return self._complete().issued

    @property  # type: ignore[override]
    def frame(self) -> np.ndarray:
        return self._complete().frame

    @property  # type: ignore[override]
    def poses(self) -> np.ndarray:
        return self._complete().poses

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_frames={self._n_total}, steps_done={self.steps_done})"

    __eq__ = object.__eq__
    __hash__ = object.__hash__


class TransformedOnlineStream(OnlinePoseStream):
    """An online stream seen in another world frame: every estimate becomes T @ pose."""

    def __init__(self, base: OnlinePoseStream, T: np.ndarray, meta: Optional[dict] = None):
        super().__init__(base._n_total, dict(base.meta, **(meta or {})))
        self.base = base
        self.T = np.asarray(T, dtype=np.float64)

    def _compute(self, t: int) -> dict[int, np.ndarray]:
        return {f: self.T @ p for f, p in self.base.step(t).items()}


class OnlineEstimates:
    """An online stream's estimates for a run of ``n`` steps, read like the ``{t: {frame: pose}}``
    dict the runner builds for a precomputed stream: ``get(t)`` computes step t when asked
    (frames >= n are cut off)."""

    online = True  # the runner's warm-up does not look ahead in an online stream

    def __init__(self, stream: OnlinePoseStream, n: int):
        self.stream = stream
        self.n = int(n)

    def get(self, t: int, default: Optional[dict] = None) -> Optional[dict[int, np.ndarray]]:
        if not 0 <= int(t) < self.n:
            return default
        return {f: p for f, p in self.stream.step(int(t)).items() if f < self.n}
