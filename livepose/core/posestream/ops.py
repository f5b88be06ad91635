"""Operations on pose streams: completing a file's stream for a dataset, update statistics.

A stream a spec hands to the scheduler has, for every frame f of the dataset, a first
estimate issued at t = f (the tracking estimate; non-finite when tracking was lost).
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from livepose.core.errors import DataFormatError
from livepose.core.posestream.stream import PoseStream


def lost_pose() -> np.ndarray:
    """The 4x4 written for a lost estimate: NaN rotation and translation, bottom row 0 0 0 1."""
    p = np.full((4, 4), np.nan)
    p[3] = [0.0, 0.0, 0.0, 1.0]
    return p


def sort_stream(issued: np.ndarray, frame: np.ndarray, poses: np.ndarray, meta: Optional[dict] = None) -> PoseStream:
    """A PoseStream sorted by issuing index; the given order is kept within one index."""
    issued = np.asarray(issued, dtype=np.int64)
    frame = np.asarray(frame, dtype=np.int64)
    order = np.argsort(issued, kind="stable")
    return PoseStream(issued=issued[order], frame=frame[order], poses=np.asarray(poses, dtype=np.float64)[order], meta=dict(meta or {}))


def complete_for_dataset(stream: PoseStream, n_frames: int, source: str = "pose stream") -> PoseStream:
    """Check ``stream`` against a dataset of ``n_frames`` and give every frame f an estimate
    issued at t = f: a frame whose first estimate comes later (or never) is lost until then.

    Raises DataFormatError when the stream refers to a frame the dataset does not have.
    """
    if len(stream) and int(stream.frame.max()) >= n_frames:
        k = int(np.argmax(stream.frame >= n_frames))
        raise DataFormatError(
            f"{source}: an estimate for frame {int(stream.frame[k])} (issued at {int(stream.issued[k])}), "
            f"but the dataset has only {n_frames} frames (0..{n_frames - 1})"
        )
    own = stream.frame == stream.issued
    has_own = np.zeros(n_frames, dtype=bool)
    has_own[stream.frame[own]] = True
    missing = np.flatnonzero(~has_own)
    if missing.size == 0:
        return stream
    issued = np.concatenate([missing, stream.issued])  # inserted first: any estimate in the file at t=f wins
    frame = np.concatenate([missing, stream.frame])
    poses = np.concatenate([np.broadcast_to(lost_pose(), (missing.size, 4, 4)), stream.poses])
    meta = dict(stream.meta)
    meta["n_inserted_lost"] = int(missing.size)
    return sort_stream(issued, frame, poses, meta)


def total_update_distance(stream: PoseStream) -> tuple[np.ndarray, np.ndarray]:
    """Per frame: the sum of camera-centre distances between its consecutive estimates.

    Lost (non-finite) estimates are skipped, so a lost stretch that is later re-estimated
    counts the jump between the last valid estimate before and the first one after.

    Returns (frames (K,), distance (K,) metres) over the distinct frame indices.
    """
    if len(stream) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    centres = np.asarray(stream.poses)[:, :3, 3]
    valid = np.isfinite(np.asarray(stream.poses)[:, :3, :]).all(axis=(1, 2))
    frames_all = np.unique(stream.frame)
    f = stream.frame[valid]
    c = centres[valid]
    order = np.argsort(f, kind="stable")  # stream order is issue order: stable keeps it per frame
    f, c = f[order], c[order]
    step = np.linalg.norm(np.diff(c, axis=0), axis=1)
    same = f[1:] == f[:-1]
    dist = np.zeros(frames_all.size)
    np.add.at(dist, np.searchsorted(frames_all, f[1:][same]), step[same])
    return frames_all, dist


def stream_stats(stream: PoseStream) -> dict:
    """The summary ``livepose posestream stats`` prints (see docs/data.md).

    n_frames: distinct frame indices; n_estimates: lines; n_update_events: distinct issuing
    indices that carry an estimate for an earlier frame; frac_updated: fraction of frames
    with at least one estimate issued after the frame itself; frac_ge_*: fractions of
    frames whose total update distance is at least 0.5 / 1 / 2 m.
    """
    frames, dist = total_update_distance(stream)
    n = int(frames.size)
    later = stream.issued > stream.frame
    updated = np.unique(stream.frame[later])
    valid = np.isfinite(np.asarray(stream.poses)[:, :3, :]).all(axis=(1, 2))
    out = {
        "n_frames": n,
        "n_estimates": int(len(stream)),
        "n_update_events": int(np.unique(stream.issued[later]).size),
        "frac_updated": float(updated.size / n) if n else 0.0,
        "frac_ge_0_5m": float(np.mean(dist >= 0.5)) if n else 0.0,
        "frac_ge_1m": float(np.mean(dist >= 1.0)) if n else 0.0,
        "frac_ge_2m": float(np.mean(dist >= 2.0)) if n else 0.0,
        "median_update_m": float(np.median(dist)) if n else 0.0,
        "max_update_m": float(dist.max()) if n else 0.0,
        "n_lost_estimates": int((~valid).sum()),
    }
    return out
