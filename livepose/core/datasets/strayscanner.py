"""Stray Scanner captures (``dataset=strayscanner``): iPhone / iPad LiDAR, as the app exports them.

Layout of ``root`` (one capture folder, named after a hash by the app)::

    rgb.mp4              the colour video (HEVC from the app; any codec PyAV decodes)
    depth/000000.png     uint16 millimetres, one per video frame, lower resolution (256x192)
    confidence/000000.png  uint8 0 (low), 1 (medium), 2 (high), the depth's size (optional)
    camera_matrix.csv    3x3 intrinsics for the RGB resolution (comma-separated rows)
    odometry.csv         header ``timestamp, frame, x, y, z, qx, qy, qz, qw`` (newer app
                         versions add ``fx, fy, cx, cy``: per-frame RGB intrinsics, used
                         when present); one row per frame

Poses: the app writes ARKit's camera-to-world with its rotation already turned into
OpenCV camera axes (``q = q_ARKit * q_AC``, q_AC = 180 deg about x, in the app's
``OdometryEncoder.swift``), so the file is camera-to-world, OpenCV axes, metres, in
ARKit's gravity-aligned world (y up, origin where the session started). ``nan`` rows
(no pose: the app's dual-camera mode) are frames without ground truth.

Depth and RGB sizes: ``dataset.resolution=depth`` (default) delivers frames at the depth
map's size, the RGB resized to it (area filter) and the RGB intrinsics scaled with
:func:`~livepose.core.datasets.base.intrinsics_for_size`; ``resolution=rgb`` delivers the
RGB size with depth and confidence upsampled nearest-neighbour. ``dataset.height`` and
``dataset.width`` override both. Depth with confidence below ``dataset.min_confidence``
(default 1) is set to 0 (invalid).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Optional

import numpy as np

from livepose.core.datasets.base import PreloadedDataset, intrinsics_for_size
from livepose.core.datasets.capture import (
    check_keys,
    check_unit_quaternions,
    choice,
    confidence_threshold,
    fit_nearest,
    number,
    output_size,
    poses_from_quat,
    read_csv_table,
    read_image_checked,
    size_from_config,
    VideoFrames,
)
from livepose.core.datasets.conventions import PoseConvention
from livepose.core.datasets.io import check_intrinsics, image_size_of, plain_config, read_depth_png, read_matrix, resolve_root
from livepose.core.errors import DataFormatError
from livepose.core.interfaces import Frame

_NUMBERED = re.compile(r"^(\d+)\.png$")
ODOMETRY_COLUMNS = ("timestamp", "frame", "x", "y", "z", "qx", "qy", "qz", "qw")
INTRINSIC_COLUMNS = ("fx", "fy", "cx", "cy")
KEYS = ("name", "root", "scene", "resolution", "height", "width", "min_confidence", "depth_scale", "video_cache_frames")


def _numbered_pngs(folder: Path) -> dict[int, Path]:
    out: dict[int, Path] = {}
    if not folder.is_dir():
        return out
    for p in folder.iterdir():
        m = _NUMBERED.match(p.name)
        if m:
            out[int(m.group(1))] = p
    return out


class StrayScannerDataset(PreloadedDataset):
    """A Stray Scanner capture; frame i is odometry row i (``frame`` column 0..N-1)."""

    name = "strayscanner"
    native_pose_convention = PoseConvention("c2w", "opencv")
    #: ARKit's world is gravity-aligned with y up
    world_up = np.array([0.0, 1.0, 0.0])

    def __init__(self, root: Path, resolution: str = "depth", size: Optional[tuple[int, int]] = None,
                 min_confidence: int = 1, depth_scale: float = 1000.0, scene: str = "", video_cache_frames: int = 4):
        self.root = Path(root)
        self.scene = scene or self.root.name
        self.depth_scale = float(depth_scale)
        self.min_confidence = int(min_confidence)
        odo_path = self.root / "odometry.csv"
        cols, lines, _ = read_csv_table(odo_path, ODOMETRY_COLUMNS, "the per-frame poses", optional=INTRINSIC_COLUMNS)
        ids = cols["frame"]
        if not np.all(np.isfinite(ids)) or np.any(ids != np.round(ids)) or np.any(ids < 0):
            k = int(np.flatnonzero(~np.isfinite(ids) | (ids != np.round(ids)) | (ids < 0))[0])
            raise DataFormatError(f"{odo_path}:{lines[k]}: column 'frame' must be a frame number like 000005, got {ids[k]!r}")
        ids = ids.astype(np.int64)
        dup = np.flatnonzero(np.diff(ids) <= 0)
        if dup.size:
            k = int(dup[0]) + 1
            raise DataFormatError(f"{odo_path}:{lines[k]}: frame {ids[k]:06d} after frame {ids[k - 1]:06d}: expected increasing frame numbers")
        self.video = VideoFrames(self.root / "rgb.mp4", cache_frames=video_cache_frames)
        depths = _numbered_pngs(self.root / "depth")
        n_expected = max(len(self.video), len(depths), int(ids[-1]) + 1)
        missing = sorted(set(range(n_expected)) - set(ids.tolist()))
        if missing:
            have = f"rgb.mp4 has {len(self.video)} frames" + (f", depth/ {len(depths)} maps" if depths else "")
            raise DataFormatError(
                f"{odo_path}: no row for frame {missing[0]:06d}" + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else "")
                + f"; {have}: expected one row per frame"
            )
        n = int(ids.size)
        if len(self.video) != n:
            raise DataFormatError(
                f"{self.video.path}: {len(self.video)} video frames, but {odo_path.name} has {n} rows "
                f"(expected one frame per row; a truncated video has fewer)"
            )
        self.video.read(n - 1)  # a recording cut short breaks at its end: fail now, not mid-run
        self._timestamps = cols["timestamp"]
        q = np.stack([cols[k] for k in ("qx", "qy", "qz", "qw")], axis=1)
        t = np.stack([cols[k] for k in ("x", "y", "z")], axis=1)
        check_unit_quaternions(q, odo_path, lines)
        self._poses = poses_from_quat(q, t)

        self.rgb_hw = (self.video.height, self.video.width)
        self._depths: Optional[list[Path]] = None
        self._confs: Optional[list[Path]] = None
        self.depth_hw: Optional[tuple[int, int]] = None
        if depths:
            if len(depths) != n:
                absent = sorted(set(range(n)) - set(depths))[:3]
                raise DataFormatError(f"{self.root / 'depth'}: expected {n} depth maps (one per frame), got {len(depths)}; missing {[f'{i:06d}.png' for i in absent]}")
            self._depths = [depths[i] for i in range(n)]
            self.depth_hw = image_size_of(self._depths[0])
            confs = _numbered_pngs(self.root / "confidence")
            if confs:
                if sorted(confs) != list(range(n)):
                    absent = sorted(set(range(n)) - set(confs))[:3]
                    raise DataFormatError(f"{self.root / 'confidence'}: expected {n} confidence maps (one per depth map), got {len(confs)}; missing {[f'{i:06d}.png' for i in absent]}")
                self._confs = [confs[i] for i in range(n)]
                conf_hw = image_size_of(self._confs[0])
                if conf_hw != self.depth_hw:
                    raise DataFormatError(f"{self._confs[0]}: expected a confidence map of the depth's size {self.depth_hw[1]}x{self.depth_hw[0]}, got {conf_hw[1]}x{conf_hw[0]}")

        self._K_rgb = self._read_intrinsics(cols, lines)
        self._hw = output_size(resolution, self.rgb_hw, self.depth_hw, size)
        self._K = np.stack([intrinsics_for_size(K, self.rgb_hw, self._hw) for K in self._K_rgb]) if self._K_rgb.ndim == 3 \
            else intrinsics_for_size(self._K_rgb, self.rgb_hw, self._hw)

    def _read_intrinsics(self, cols: dict, lines: list[int]) -> np.ndarray:
        """(3, 3) from camera_matrix.csv, or (N, 3, 3) from odometry.csv's fx fy cx cy when all are there."""
        if all(k in cols for k in INTRINSIC_COLUMNS) and all(np.isfinite(cols[k]).all() for k in INTRINSIC_COLUMNS):
            fx, fy, cx, cy = (cols[k] for k in INTRINSIC_COLUMNS)
            bad = np.flatnonzero((fx <= 0) | (fy <= 0))
            if bad.size:
                raise DataFormatError(f"{self.root / 'odometry.csv'}:{lines[int(bad[0])]}: expected positive fx, fy")
            K = np.zeros((fx.size, 3, 3))
            K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = fx, fy, cx, cy, 1.0
            self._check_principal_point(K[0], self.root / "odometry.csv")
            return K
        path = self.root / "camera_matrix.csv"
        K = check_intrinsics(read_matrix(path, 3, 3, "the 3x3 camera matrix of the RGB video (comma-separated rows)"), path)
        self._check_principal_point(K, path)
        return K

    def _check_principal_point(self, K: np.ndarray, path: Path) -> None:
        h, w = self.rgb_hw
        if not (0 < K[0, 2] < w and 0 < K[1, 2] < h):
            raise DataFormatError(
                f"{path}: principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) lies outside the {w}x{h} video: "
                f"expected the intrinsics of the RGB resolution"
            )

    @property
    def timestamps(self) -> np.ndarray:
        """(N,) seconds (ARKit's clock), from odometry.csv."""
        return self._timestamps.copy()

    @property
    def fps(self) -> float:
        """Frame rate from the timestamps (median step), else the video's; the simulator's clock."""
        steps = np.diff(self._timestamps)
        steps = steps[np.isfinite(steps) & (steps > 0)]
        if steps.size:
            return float(1.0 / np.median(steps))
        return float(self.video.fps or 30.0)

    @property
    def has_depth(self) -> bool:
        return self._depths is not None

    def intrinsics(self, index: int) -> np.ndarray:
        return (self._K[index] if self._K.ndim == 3 else self._K).copy()

    def _depth(self, index: int) -> Optional[np.ndarray]:
        if self._depths is None:
            return None
        path = self._depths[index]
        depth = read_depth_png(path, self.depth_scale)
        if depth.shape != self.depth_hw:
            raise DataFormatError(f"{path}: expected a {self.depth_hw[1]}x{self.depth_hw[0]} depth map like the first one, got {depth.shape[1]}x{depth.shape[0]}")
        if self._confs is not None and self.min_confidence > 0:
            conf = read_image_checked(self._confs[index], str(self._confs[index]), self.depth_hw, mode="")
            if conf.ndim != 2:
                raise DataFormatError(f"{self._confs[index]}: expected a single-channel confidence map (0-2), got shape {conf.shape}")
            depth = np.where(conf >= self.min_confidence, depth, np.float32(0.0)).astype(np.float32)
        return fit_nearest(depth, self._hw)

    def frame(self, index: int) -> Frame:
        image = self.video.read(index, None if self._hw == self.rgb_hw else self._hw)
        return Frame(index=index, image=image, intrinsics=self.intrinsics(index), depth=self._depth(index),
                     gt_pose=self._poses[index].copy(), name=f"{index:06d}")

    def depth(self, index: int) -> tuple[Optional[np.ndarray], np.ndarray]:
        """Frame ``index``'s depth and intrinsics, without decoding the video."""
        return self._depth(index), self.intrinsics(index)


def open_strayscanner(cfg: Any) -> StrayScannerDataset:
    """``dataset=strayscanner``: root (required), resolution, height/width, min_confidence, depth_scale."""
    c = plain_config(cfg)
    check_keys(c, "strayscanner", KEYS)
    where = "dataset"
    return StrayScannerDataset(
        resolve_root(c, "strayscanner"),
        resolution=choice(c, "resolution", where, ("depth", "rgb"), "depth"),
        size=size_from_config(c, where),
        min_confidence=confidence_threshold(c, where),
        depth_scale=number(c, "depth_scale", where, 1000.0),
        scene=str(c.get("scene") or ""),
        video_cache_frames=int(number(c, "video_cache_frames", where, 4, integer=True, positive=False, minimum=0)),
    )
