"""DeepVideoMVS scene folders (``dataset=dvmvs``), e.g. ``../shared/data/hololens-000``.

Layout::

    K.txt           3x3 intrinsics for the image size
    poses.txt       one row-major 4x4 camera-to-world (metres, OpenCV axes) per image
    images/*.png    8-bit RGB; the sorted file names are the capture order (gaps allowed)
    depth/*.png     optional: uint16 millimetres, same names; 0 = no depth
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
    read_pose_lines,
    read_rgb,
    require_dir,
    resize_depth,
    resize_rgb,
    resolve_root,
    requested_size,
)
from livepose.core.errors import DataFormatError
from livepose.core.interfaces import Frame
from livepose.core.validation import node_from_config, setting

IMAGE_EXTS = (".png", ".jpg", ".jpeg")


class DVMVSDataset(PreloadedDataset):
    """A DeepVideoMVS scene: frame i is the i-th image in sorted name order.

    Args:
        root: the scene folder.
        size: optional (height, width) to resize every frame to (intrinsics scaled).
        depth_scale: depth PNG units per metre (1000: millimetres).
    """

    name = "dvmvs"

    def __init__(self, root: Path, size: Optional[tuple[int, int]] = None, depth_scale: float = 1000.0, scene: str = ""):
        self.root = Path(root)
        self.scene = scene or self.root.name
        self.depth_scale = check_depth_scale(depth_scale)
        images_dir = require_dir(self.root / "images", "images/ with one RGB image per frame")
        self._images = sorted(p for p in images_dir.iterdir() if p.suffix.lower() in IMAGE_EXTS)
        if not self._images:
            raise DataFormatError(f"{images_dir}: expected RGB images (*.png, *.jpg), found none")
        n = len(self._images)
        depth_dir = self.root / "depth"
        self._depths: Optional[list[Path]] = None
        if depth_dir.is_dir():
            depths = {p.stem: p for p in depth_dir.iterdir() if p.suffix.lower() == ".png"}
            if len(depths) != n:
                raise DataFormatError(f"{depth_dir}: expected {n} depth PNGs (one per image in images/), got {len(depths)}")
            missing = [p.name for p in self._images if p.stem not in depths]
            if missing:
                raise DataFormatError(f"{depth_dir}: expected a depth PNG named like each image, missing {missing[:3]}")
            self._depths = [depths[p.stem] for p in self._images]
        self._poses = read_pose_lines(self.root / "poses.txt", n, "one row-major 4x4 camera-to-world matrix per image")
        K_path = self.root / "K.txt"
        self._K_native = check_intrinsics(read_matrix(K_path, 3, 3, "3x3 camera intrinsics"), K_path)
        self._native_hw = image_size_of(self._images[0])
        check_intrinsics_for_size(self._K_native, self._native_hw, K_path)
        self._hw = tuple(size) if size is not None else self._native_hw
        self._K = intrinsics_for_size(self._K_native, self._native_hw, self._hw)

    @property
    def has_depth(self) -> bool:
        return self._depths is not None

    def frame(self, index: int) -> Frame:
        path = self._images[index]
        image = resize_rgb(read_rgb(path, self._native_hw), self._hw)
        depth = None
        if self._depths is not None:
            depth = read_depth_png(self._depths[index], self.depth_scale, expected_hw=self._native_hw)
            depth = resize_depth(depth, self._hw)
        return Frame(index=index, image=image, intrinsics=self._K.copy(), depth=depth, gt_pose=self._poses[index].copy(), name=path.stem)

    def depth(self, index: int) -> tuple[Optional[np.ndarray], np.ndarray]:
        """Frame ``index``'s depth and intrinsics as :meth:`frame` gives them, without decoding the RGB image."""
        if self._depths is None:
            return None, self._K.copy()
        depth = resize_depth(read_depth_png(self._depths[index], self.depth_scale, expected_hw=self._native_hw), self._hw)
        return depth, self._K.copy()


@dataclass(frozen=True)
class DVMVSConfig:
    """The ``dataset=dvmvs`` node (configs/dataset/dvmvs.yaml)."""

    root: Optional[str] = setting(None, "the scene folder (required; relative paths are taken from the current directory)")
    scene: Optional[str] = setting(None, "the name written to metrics.json (default: the folder name)")
    height: Optional[int] = setting(None, "resize every frame to height x width (intrinsics scaled); null = native size", ge=1)
    width: Optional[int] = setting(None, "see height", ge=1)
    depth_scale: float = setting(1000.0, "depth PNG units per metre (1000: millimetres)", gt=0)


def open_dvmvs(cfg: Any) -> DVMVSDataset:
    """``dataset=dvmvs``: keys root (required), height/width (optional resize), depth_scale, scene."""
    c = node_from_config(DVMVSConfig, cfg, "dataset", label="dataset=dvmvs")
    return DVMVSDataset(
        resolve_root({"root": c.root}, "dvmvs"),
        size=requested_size({"height": c.height, "width": c.width}),
        depth_scale=c.depth_scale,
        scene=c.scene or "",
    )
