"""TUM RGB-D sequences (``dataset=tum``).

Layout of ``root``::

    rgb.txt           "timestamp rgb/<file>.png" per line ('#' comments)
    depth.txt         "timestamp depth/<file>.png" per line; depth PNGs are uint16, 5000 per metre
    groundtruth.txt   "timestamp tx ty tz qx qy qz qw" per line (camera-to-world, optical frame)

Frames are the rgb images in rgb.txt order that have a depth image within
``dataset.max_dt`` seconds (nearest timestamp, each depth used once at most, as TUM's
associate.py does). The ground-truth pose of a frame is interpolated at its rgb
timestamp (linear translation, slerp rotation) between the two bracketing samples when
they are at most ``dataset.max_gt_gap`` seconds apart, else it is invalid (NaN).
TUM ships no intrinsics file: they come from ``dataset.fx/fy/cx/cy`` (default: TUM's ROS
default 525 / 525 / 319.5 / 239.5; use the per-camera values of the TUM site for
freiburg1-3), unless the folder has a ``K.txt`` (3x3, or ``dataset.intrinsics_file``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np

from livepose.core.datasets.base import PreloadedDataset, intrinsics_for_size
from livepose.core.datasets.io import (
    check_depth_scale,
    check_intrinsics,
    check_intrinsics_for_size,
    image_size_of,
    read_depth_png,
    read_matrix,
    read_rgb,
    require_file,
    requested_size,
    resize_depth,
    resize_rgb,
    resolve_root,
)
from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.interfaces import Frame
from livepose.core.validation import node_from_config, setting


def read_timestamped_list(path: Path, n_fields: int, what: str) -> tuple[np.ndarray, list[list[str]]]:
    """(timestamps (N,), the other fields per line) of a TUM list file; '#' lines skipped."""
    require_file(path, what)
    stamps, rest = [], []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        fields = s.replace(",", " ").split()
        if len(fields) != n_fields:
            raise DataFormatError(f"{path}:{lineno}: expected {n_fields} fields ({what}), got {len(fields)}: {s[:80]!r}")
        try:
            stamps.append(float(fields[0]))
        except ValueError:
            raise DataFormatError(f"{path}:{lineno}: expected a timestamp in seconds first, got {fields[0]!r}") from None
        rest.append(fields[1:])
    if not stamps:
        raise DataFormatError(f"{path}: expected {what}, found no entries")
    return np.asarray(stamps), rest


def associate(t_a: np.ndarray, t_b: np.ndarray, max_dt: float) -> list[tuple[int, int]]:
    """Greedy nearest-timestamp matching, closest pairs first, each index used once."""
    pairs = []
    order_b = np.argsort(t_b)
    sb = t_b[order_b]
    cands = []
    for i, t in enumerate(t_a):
        k = np.searchsorted(sb, t)
        for j in (k - 1, k):
            if 0 <= j < sb.size and abs(sb[j] - t) <= max_dt:
                cands.append((abs(sb[j] - t), i, int(order_b[j])))
    used_a, used_b = set(), set()
    for _, i, j in sorted(cands):
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    return sorted(pairs)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions qx qy qz qw (unit) -> (N, 3, 3) rotations."""
    x, y, z, w = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], 1)


def read_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(timestamps (M,), translations (M, 3), unit quaternions (M, 4) xyzw) from groundtruth.txt."""
    stamps, rest = read_timestamped_list(path, 8, "timestamp tx ty tz qx qy qz qw")
    vals = []
    lines = [ln for ln in path.read_text(errors="replace").splitlines()]
    data_lines = [k + 1 for k, ln in enumerate(lines) if ln.strip() and not ln.strip().startswith("#")]
    for fields, lineno in zip(rest, data_lines):
        try:
            v = np.array([float(x) for x in fields])
        except ValueError:
            raise DataFormatError(f"{path}:{lineno}: expected 7 numbers tx ty tz qx qy qz qw after the timestamp, got {fields}") from None
        norm = np.linalg.norm(v[3:])
        if not np.all(np.isfinite(v)) or abs(norm - 1.0) > 1e-2:
            raise DataFormatError(f"{path}:{lineno}: expected a finite pose with a unit quaternion qx qy qz qw, got norm {norm:.4f}")
        vals.append(np.concatenate([v[:3], v[3:] / norm]))
    arr = np.asarray(vals)
    order = np.argsort(stamps, kind="stable")
    return stamps[order], arr[order, :3], arr[order, 3:]


def interpolate_poses(t_query: np.ndarray, t_gt: np.ndarray, trans: np.ndarray, quat: np.ndarray, max_gap: float) -> np.ndarray:
    """(N, 4, 4) camera-to-world at ``t_query``; NaN where no bracketing samples within ``max_gap``."""
    from scipy.spatial.transform import Rotation, Slerp

    out = np.full((t_query.size, 4, 4), np.nan)
    k = np.searchsorted(t_gt, t_query)
    for n, (t, j) in enumerate(zip(t_query, k)):
        if j < t_gt.size and t_gt[j] == t:
            lo = hi = j
        elif 0 < j < t_gt.size:
            lo, hi = j - 1, j
        else:
            continue
        if t_gt[hi] - t_gt[lo] > max_gap:
            continue
        a = 0.0 if hi == lo else (t - t_gt[lo]) / (t_gt[hi] - t_gt[lo])
        if hi == lo:
            R = Rotation.from_quat(quat[lo]).as_matrix()
        else:
            R = Slerp([0.0, 1.0], Rotation.from_quat(quat[[lo, hi]]))([a]).as_matrix()[0]
        out[n] = np.eye(4)
        out[n, :3, :3] = R
        out[n, :3, 3] = (1 - a) * trans[lo] + a * trans[hi]
    return out


class TUMDataset(PreloadedDataset):
    name = "tum"

    def __init__(self, root: Path, K: np.ndarray, size: Optional[tuple[int, int]] = None, depth_scale: float = 5000.0,
                 max_dt: float = 0.02, max_gt_gap: float = 0.1, min_associated: float = 0.5, scene: str = ""):
        self.root = Path(root)
        self.scene = scene or self.root.name
        self.depth_scale = check_depth_scale(depth_scale)
        t_rgb, rgb_rest = read_timestamped_list(self.root / "rgb.txt", 2, "timestamp filename")
        t_depth, depth_rest = read_timestamped_list(self.root / "depth.txt", 2, "timestamp filename")
        pairs = associate(t_rgb, t_depth, max_dt)
        if len(pairs) < min_associated * t_rgb.size:
            raise DataFormatError(
                f"{self.root / 'depth.txt'}: expected a depth image within {max_dt} s of each of the {t_rgb.size} "
                f"entries of rgb.txt, matched only {len(pairs)} (frame count / timestamp mismatch)"
            )
        self._rgb = [self.root / rgb_rest[i][0] for i, _ in pairs]
        self._depth = [self.root / depth_rest[j][0] for _, j in pairs]
        for p in (self._rgb[0], self._depth[0], self._rgb[-1], self._depth[-1]):
            require_file(p, "an image listed in rgb.txt / depth.txt")
        self._stamps = np.array([t_rgb[i] for i, _ in pairs])
        t_gt, trans, quat = read_groundtruth(self.root / "groundtruth.txt")
        self._poses = interpolate_poses(self._stamps, t_gt, trans, quat, max_gt_gap)
        self._native_hw = image_size_of(self._rgb[0])
        check_intrinsics_for_size(K, self._native_hw, self.root / "K.txt (or dataset.fx/fy/cx/cy)")
        self._hw = tuple(size) if size is not None else self._native_hw
        self._K = intrinsics_for_size(K, self._native_hw, self._hw)

    @property
    def timestamps(self) -> np.ndarray:
        return self._stamps.copy()

    def frame(self, index: int) -> Frame:
        image = resize_rgb(read_rgb(self._rgb[index], self._native_hw), self._hw)
        depth = resize_depth(read_depth_png(self._depth[index], self.depth_scale, expected_hw=self._native_hw), self._hw)
        return Frame(index=index, image=image, intrinsics=self._K.copy(), depth=depth, gt_pose=self._poses[index].copy(),
                     name=f"{self._stamps[index]:.6f}")


@dataclass(frozen=True)
class TUMConfig:
    """The ``dataset=tum`` node (configs/dataset/tum.yaml)."""

    root: Optional[str] = setting(None, "the sequence folder (required)")
    scene: Optional[str] = setting(None, "the name written to metrics.json (default: the folder name)")
    fx: float = setting(525.0, "focal length x in pixels (TUM ships no intrinsics file)", gt=0)
    fy: float = setting(525.0, "focal length y in pixels", gt=0)
    cx: float = setting(319.5, "principal point x in pixels")
    cy: float = setting(239.5, "principal point y in pixels")
    intrinsics_file: Optional[str] = setting(None, "a 3x3 K file (relative to root); default: <root>/K.txt when present")
    height: Optional[int] = setting(None, "resize every frame to height x width; null = native size", ge=1)
    width: Optional[int] = setting(None, "see height", ge=1)
    depth_scale: float = setting(5000.0, "depth PNG units per metre (TUM: 5000)", gt=0)
    max_dt: float = setting(0.02, "seconds between an rgb image and its depth image", ge=0)
    max_gt_gap: float = setting(0.1, "seconds between the ground-truth samples a pose is interpolated from", ge=0)


def open_tum(cfg: Any) -> TUMDataset:
    """``dataset=tum``: root (required), fx/fy/cx/cy, height/width, depth_scale, max_dt, max_gt_gap."""
    c = node_from_config(TUMConfig, cfg, "dataset", label="dataset=tum")
    K = np.array([[c.fx, 0.0, c.cx], [0.0, c.fy, c.cy], [0.0, 0.0, 1.0]])
    root = resolve_root({"root": c.root}, "tum")
    k_path = Path(c.intrinsics_file) if c.intrinsics_file else root / "K.txt"
    if not k_path.is_absolute():
        k_path = root / k_path
    if c.intrinsics_file or k_path.is_file():
        K = check_intrinsics(read_matrix(k_path, 3, 3, "3x3 camera intrinsics"), k_path)
    return TUMDataset(
        root, K, size=requested_size({"height": c.height, "width": c.width}),
        depth_scale=c.depth_scale, max_dt=c.max_dt, max_gt_gap=c.max_gt_gap, scene=c.scene or "",
    )
