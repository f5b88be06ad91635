"""``posestream=trajectory``: a trajectory file as the pose stream (no updates).

Formats (``posestream.format``):

* ``tum``: ``timestamp tx ty tz qx qy qz qw`` per line (``#`` comments), as the TUM
  benchmark tools and ORB-SLAM write trajectories;
* ``kitti``: 12 numbers per line, a row-major 3x4 matrix, one line per frame.

Matching to frames (``posestream.match``): ``timestamp`` gives each frame the pose whose
timestamp is nearest to the frame's (the dataset's ``timestamps``: TUM, Stray Scanner,
Record3D) within ``posestream.max_dt`` seconds, each pose used once; ``line`` gives frame
k the k-th pose; ``auto`` picks ``timestamp`` when the dataset has timestamps and the file
has them, else ``line``. Frames without a pose are lost (non-finite). Every estimate is
issued at its own frame and never updated, as with ``posestream=static``.

The file's poses are read as ``posestream.convention`` (``c2w | w2c``) and ``axes``
(``opencv | opengl``) say, translations times ``posestream.scale``; then the
pose-convention checks run on them (with the dataset's depth when it has some) and warn
when they look like another convention.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from livepose.core.datasets.capture import check_unit_quaternions, choice, number, poses_from_quat
from livepose.core.datasets.conventions import PoseConvention, check_poses, to_livepose
from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.posestream.stream import PoseStream

KEYS = ("name", "file", "format", "match", "max_dt", "convention", "axes", "scale")


def read_trajectory(path: Path, fmt: str) -> tuple[np.ndarray | None, np.ndarray]:
    """(timestamps (M,) or None for kitti, (M, 4, 4) matrices as stored) of a trajectory file."""
    if not path.is_file():
        raise DataFormatError(f"{path}: missing trajectory file (expected {fmt} format)")
    n_fields = 8 if fmt == "tum" else 12
    what = "timestamp tx ty tz qx qy qz qw" if fmt == "tum" else "12 numbers: a row-major 3x4 pose"
    rows, lines = [], []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        f = s.replace(",", " ").split()
        if len(f) != n_fields:
            raise DataFormatError(f"{path}:{lineno}: expected {n_fields} numbers ({what}), got {len(f)} fields")
        try:
            rows.append([float(x) for x in f])
        except ValueError:
            raise DataFormatError(f"{path}:{lineno}: expected {n_fields} numbers ({what}), got non-numeric text {s[:80]!r}") from None
        lines.append(lineno)
    if not rows:
        raise DataFormatError(f"{path}: expected {what} lines, found none")
    a = np.asarray(rows, dtype=np.float64)
    if fmt == "tum":
        if not np.isfinite(a[:, 0]).all():
            k = int(np.flatnonzero(~np.isfinite(a[:, 0]))[0])
            raise DataFormatError(f"{path}:{lines[k]}: expected a finite timestamp, got {a[k, 0]}")
        check_unit_quaternions(a[:, 4:8], path, lines)
        return a[:, 0], poses_from_quat(a[:, 4:8], a[:, 1:4])
    M = np.zeros((a.shape[0], 4, 4))
    M[:, :3, :] = a.reshape(-1, 3, 4)
    M[:, 3, 3] = 1.0
    M[~np.isfinite(M).all(axis=(1, 2))] = np.nan
    return None, M


def match_timestamps(t_frames: np.ndarray, t_poses: np.ndarray, max_dt: float) -> np.ndarray:
    """(N,) index of the pose matched to each frame (-1: none), nearest first, each pose once."""
    from livepose.core.datasets.tum import associate

    out = np.full(t_frames.size, -1, dtype=np.int64)
    for i, j in associate(np.asarray(t_frames, dtype=np.float64), np.asarray(t_poses, dtype=np.float64), max_dt):
        out[i] = j
    return out


def make_trajectory(cfg: Any, dataset: Any) -> PoseStream:
    from livepose.core.datasets.io import plain_config

    c = plain_config(cfg)
    check_keys_stream(c)
    value = c.get("file")
    if value in (None, "", "???"):
        raise ConfigError("posestream=trajectory: posestream.file is required (a trajectory file), e.g. posestream.file=traj.txt")
    path = Path(os.path.expanduser(str(value)))
    if not path.is_absolute():
        path = Path.cwd() / path
    where = "posestream"
    fmt = choice(c, "format", where, ("tum", "kitti"), "tum")
    match = choice(c, "match", where, ("auto", "timestamp", "line"), "auto")
    max_dt = number(c, "max_dt", where, 0.02)
    conv = PoseConvention(choice(c, "convention", where, ("c2w", "w2c"), "c2w"), choice(c, "axes", where, ("opencv", "opengl"), "opencv"))
    scale = number(c, "scale", where, 1.0)

    stamps, stored = read_trajectory(path, fmt)
    poses_file = to_livepose(stored, conv)
    poses_file[:, :3, 3] *= scale
    n = len(dataset)
    frame_times = getattr(dataset, "timestamps", None)
    if match == "auto":
        match = "timestamp" if stamps is not None and frame_times is not None else "line"
    if match == "timestamp":
        if stamps is None:
            raise ConfigError(f"posestream.match=timestamp: {path} is in the {fmt} format, which has no timestamps; use posestream.match=line")
        if frame_times is None:
            raise ConfigError(f"posestream.match=timestamp: dataset {dataset.describe()} has no frame timestamps; use posestream.match=line")
        idx = match_timestamps(np.asarray(frame_times), stamps, max_dt)
        if (idx < 0).all():
            raise DataFormatError(
                f"{path}: no pose within {max_dt} s of any frame: the trajectory spans {stamps.min():.3f}..{stamps.max():.3f} s, "
                f"the frames {float(np.min(frame_times)):.3f}..{float(np.max(frame_times)):.3f} s (another clock? posestream.match=line)"
            )
    else:
        if len(stored) > n:
            raise DataFormatError(f"{path}: {len(stored)} poses for a dataset of {n} frames (posestream.match=line gives frame k the k-th pose)")
        idx = np.full(n, -1, dtype=np.int64)
        idx[: len(stored)] = np.arange(len(stored))
    poses = np.full((n, 4, 4), np.nan)
    poses[idx >= 0] = poses_file[idx[idx >= 0]]
    frames = np.arange(n, dtype=np.int64)
    depth_of = dataset.depth if getattr(dataset, "has_depth", False) else None
    report = check_poses(poses, str(path), depth_of=depth_of, world_up=getattr(dataset, "world_up", None))
    meta = {"name": "trajectory", "file": str(path), "format": fmt, "match": match, "matched": int((idx >= 0).sum()),
            "convention": str(conv), "warnings": list(report.warnings)}
    return PoseStream(issued=frames.copy(), frame=frames, poses=poses, meta=meta)


def check_keys_stream(c: dict) -> None:
    unknown = sorted(k for k in c if k not in KEYS)
    if unknown:
        raise ConfigError(f"posestream=trajectory: unknown key(s) {['posestream.' + k for k in unknown]}; valid keys: {sorted(KEYS)}")
