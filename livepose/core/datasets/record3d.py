"""Record3D captures (``dataset=record3d``): the app's ``.r3d`` export, zipped or unzipped.

An ``.r3d`` file is a zip archive (``dataset.root`` may name it, or the folder it was
unzipped into)::

    metadata          JSON: "w", "h" (RGB size), "K" (3x3 RGB intrinsics, 9 numbers in
                      column-major order: [fx, 0, 0, 0, fy, 0, cx, cy, 1]), "poses" (one
                      [qx, qy, qz, qw, tx, ty, tz] per frame), optional "dw", "dh"
                      (depth size), "fps", "frameTimestamps"
    rgbd/0.jpg        the RGB frames (w x h)
    rgbd/0.depth      LZFSE-compressed float32 metres, dh x dw row-major; NaN = no depth
    rgbd/0.conf       optional LZFSE-compressed uint8 confidence 0-2, dh x dw

Poses are ARKit camera-to-world with ARKit's (OpenGL) camera axes (x right, y up,
z backward) in a gravity-aligned world (y up); they are converted to livepose's OpenCV
axes by flipping the camera's y and z. Depth and RGB are matched as for Stray Scanner
(``dataset.resolution=depth | rgb``, see :mod:`livepose.core.datasets.capture`);
``dataset.min_confidence`` masks depth. Reading the zip refuses members with absolute
or ``..`` paths and members that would expand past their caps (zip bombs); LZFSE streams
are checked against the metadata's depth size before they are decoded.
"""

from __future__ import annotations

import io
import math
import re
from pathlib import Path
from typing import Any, Optional

import numpy as np

from livepose.core.datasets.base import PreloadedDataset, intrinsics_for_size
from livepose.core.datasets.capture import (
    SafeArchive,
    check_keys,
    choice,
    confidence_threshold,
    fit_nearest,
    fit_rgb,
    lzfse_decode,
    output_size,
    poses_from_quat,
    read_image_checked,
    resolve_path,
    size_from_config,
)
from livepose.core.datasets.conventions import PoseConvention, to_livepose
from livepose.core.datasets.io import check_intrinsics, plain_config
from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.interfaces import Frame

_MEMBER = re.compile(r"^rgbd/(\d+)\.(jpg|depth|conf)$")
KEYS = ("name", "root", "scene", "resolution", "height", "width", "min_confidence")
#: caps on what one member may hold (the archive's declared size is checked before reading)
MAX_JPEG_BYTES = 64 << 20
MAX_COMPRESSED_DEPTH_BYTES = 64 << 20
MAX_DEPTH_PIXELS = 16_000_000


def _int_field(meta: dict, key: str, where: str, required: bool = True) -> Optional[int]:
    v = meta.get(key)
    if v is None and not required:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v != int(v) or v <= 0:
        raise DataFormatError(f"{where}: expected \"{key}\" as a positive integer, got {v!r}")
    return int(v)


class Record3DDataset(PreloadedDataset):
    """A Record3D capture; frame i is ``rgbd/i.jpg`` with ``metadata["poses"][i]``."""

    name = "record3d"
    native_pose_convention = PoseConvention("c2w", "opengl")
    world_up = np.array([0.0, 1.0, 0.0])

    def __init__(self, path: Path, resolution: str = "depth", size: Optional[tuple[int, int]] = None,
                 min_confidence: int = 1, scene: str = ""):
        self.archive = SafeArchive(path)
        self.path = Path(path)
        self.scene = scene or self.path.stem
        self.min_confidence = int(min_confidence)
        name = "metadata" if self.archive.exists("metadata") or not self.archive.exists("metadata.json") else "metadata.json"
        where = self.archive.where(name)
        if not self.archive.exists(name):
            raise DataFormatError(f"{where}: missing (expected the Record3D metadata JSON with w, h, K and poses; is this an .r3d export?)")
        meta = self.archive.read_json(name, "the Record3D metadata")
        if not isinstance(meta, dict):
            raise DataFormatError(f"{where}: expected a JSON object with w, h, K and poses, got {type(meta).__name__}")
        w, h = _int_field(meta, "w", where), _int_field(meta, "h", where)
        self.rgb_hw = (h, w)
        K = meta.get("K")
        if not isinstance(K, list) or len(K) != 9 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in K):
            raise DataFormatError(f"{where}: expected \"K\" as 9 finite numbers (the 3x3 intrinsics, column-major), got {str(K)[:80]}")
        self._K_rgb = check_intrinsics(np.asarray(K, dtype=np.float64).reshape(3, 3).T, Path(where))
        poses = meta.get("poses")
        if not isinstance(poses, list) or not poses:
            raise DataFormatError(f"{where}: expected \"poses\": one [qx, qy, qz, qw, tx, ty, tz] per frame, got {str(poses)[:80]}")
        arr = np.full((len(poses), 7), np.nan)
        for i, p in enumerate(poses):
            if not isinstance(p, list) or len(p) != 7 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in p):
                raise DataFormatError(f"{where}: poses[{i}]: expected [qx, qy, qz, qw, tx, ty, tz] (7 numbers), got {str(p)[:80]}")
            arr[i] = p
            norm = float(np.linalg.norm(arr[i, :4]))
            if np.isfinite(arr[i]).all() and abs(norm - 1.0) > 1e-2:
                raise DataFormatError(f"{where}: poses[{i}]: expected a unit quaternion qx qy qz qw, got norm {norm:.4f}")
        n = len(poses)
        self._poses = to_livepose(poses_from_quat(arr[:, :4], arr[:, 4:]), self.native_pose_convention)
        fps = meta.get("fps")
        self.fps = float(fps) if isinstance(fps, (int, float)) and not isinstance(fps, bool) and math.isfinite(fps) and fps > 0 else None
        stamps = meta.get("frameTimestamps")
        if isinstance(stamps, list) and len(stamps) == n:
            self._timestamps = np.asarray(stamps, dtype=np.float64)
        elif self.fps:
            self._timestamps = np.arange(n) / self.fps
        else:
            self._timestamps = None

        found: dict[str, set[int]] = {"jpg": set(), "depth": set(), "conf": set()}
        for member in self.archive.names():
            m = _MEMBER.match(member)
            if m:
                found[m.group(2)].add(int(m.group(1)))
        for kind, required in (("jpg", True), ("depth", False), ("conf", False)):
            have = found[kind]
            if not required and not have:
                continue
            absent = sorted(set(range(n)) - have)
            if absent:
                raise DataFormatError(
                    f"{self.archive.where(f'rgbd/{absent[0]}.{kind}')}: missing (metadata lists {n} poses; expected "
                    f"rgbd/0..{n - 1}.{kind}, {len(absent)} absent)"
                )
        self._has_depth = bool(found["depth"])
        self._has_conf = bool(found["conf"])
        self.depth_hw: Optional[tuple[int, int]] = None
        if self._has_depth:
            dw, dh = _int_field(meta, "dw", where, required=False), _int_field(meta, "dh", where, required=False)
            if dw is None or dh is None:
                dh, dw = self._infer_depth_size()
            if dh * dw > MAX_DEPTH_PIXELS:
                raise DataFormatError(f"{where}: a {dw}x{dh} depth map is larger than any phone's (refused)")
            self.depth_hw = (dh, dw)
        self._hw = output_size(resolution, self.rgb_hw, self.depth_hw, size)
        self._K = intrinsics_for_size(self._K_rgb, self.rgb_hw, self._hw)

    def _infer_depth_size(self) -> tuple[int, int]:
        """Old exports have no dw/dh: the depth map has the RGB's aspect ratio."""
        data = self.archive.read("rgbd/0.depth", MAX_COMPRESSED_DEPTH_BYTES, "LZFSE-compressed float32 depth")
        from livepose.core.datasets.capture import lzfse_raw_size

        n_pix = lzfse_raw_size(data, self.archive.where("rgbd/0.depth")) // 4
        h, w = self.rgb_hw
        dw = int(round(math.sqrt(n_pix * w / h)))
        dh = n_pix // max(dw, 1)
        if dh * dw != n_pix or dh <= 0:
            raise DataFormatError(f"{self.archive.where('metadata')}: no \"dw\"/\"dh\" and {n_pix} depth values do not form a map of the RGB's aspect ratio")
        return dh, dw

    @property
    def timestamps(self) -> Optional[np.ndarray]:
        """(N,) seconds (``frameTimestamps``, else frame / fps), or None."""
        return None if self._timestamps is None else self._timestamps.copy()

    @property
    def has_depth(self) -> bool:
        return self._has_depth

    def _read_depth(self, index: int) -> Optional[np.ndarray]:
        if not self._has_depth:
            return None
        dh, dw = self.depth_hw
        name = f"rgbd/{index}.depth"
        raw = lzfse_decode(self.archive.read(name, MAX_COMPRESSED_DEPTH_BYTES, "LZFSE-compressed float32 depth"),
                           dh * dw * 4, self.archive.where(name))
        depth = np.frombuffer(raw, dtype="<f4").reshape(dh, dw).astype(np.float32)
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0.0)).astype(np.float32)
        if self._has_conf and self.min_confidence > 0:
            cname = f"rgbd/{index}.conf"
            conf = np.frombuffer(lzfse_decode(self.archive.read(cname, MAX_COMPRESSED_DEPTH_BYTES, "LZFSE-compressed uint8 confidence"),
                                              dh * dw, self.archive.where(cname)), dtype=np.uint8).reshape(dh, dw)
            depth = np.where(conf >= self.min_confidence, depth, np.float32(0.0)).astype(np.float32)
        return fit_nearest(depth, self._hw)

    def frame(self, index: int) -> Frame:
        name = f"rgbd/{index}.jpg"
        data = self.archive.read(name, MAX_JPEG_BYTES, "a JPEG colour frame")
        image = fit_rgb(read_image_checked(io.BytesIO(data), self.archive.where(name), self.rgb_hw), self._hw)
        return Frame(index=index, image=image, intrinsics=self._K.copy(), depth=self._read_depth(index),
                     gt_pose=self._poses[index].copy(), name=str(index))

    def depth(self, index: int) -> tuple[Optional[np.ndarray], np.ndarray]:
        """Frame ``index``'s depth and intrinsics without decoding the JPEG."""
        return self._read_depth(index), self._K.copy()


def open_record3d(cfg: Any) -> Record3DDataset:
    """``dataset=record3d``: root (an .r3d file or its unzipped folder), resolution, height/width, min_confidence."""
    c = plain_config(cfg)
    check_keys(c, "record3d", KEYS)
    path = resolve_path(c.get("root"), "dataset=record3d: dataset.root (an .r3d file or the folder it was unzipped into)")
    if not path.exists():
        raise ConfigError(f"dataset=record3d: dataset.root={c.get('root')!r} does not exist (resolved to {path})")
    return Record3DDataset(
        path,
        resolution=choice(c, "resolution", "dataset", ("depth", "rgb"), "depth"),
        size=size_from_config(c, "dataset"),
        min_confidence=confidence_threshold(c, "dataset"),
        scene=str(c.get("scene") or ""),
    )
