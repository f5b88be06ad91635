"""7-Scenes sequences in the tsdf-fusion layout (``dataset=sevenscenes``).

Layout of ``root`` (one sequence folder, e.g. ``chess/seq-01``)::

    frame-000000.color.png | .jpg   RGB
    frame-000000.depth.png          uint16 millimetres; 0 and 65535 = invalid
    frame-000000.pose.txt           4x4 camera-to-world
    camera-intrinsics.txt           3x3 (here or in the parent folder); 7-Scenes itself
                                    ships none: write fx 585 0 320 / 0 585 240 / 0 0 1

Frame i is the i-th frame number in sorted order; colour and depth are brought to one
size (default: the depth size) with the intrinsics scaled to it (the file gives them
for the depth image).
"""

from __future__ import annotations

import re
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
    read_pose_file,
    read_rgb,
    requested_size,
    resize_depth,
    resize_rgb,
    resolve_root,
)
from livepose.core.errors import DataFormatError
from livepose.core.interfaces import Frame
from livepose.core.validation import node_from_config, setting

_NAME = re.compile(r"^frame-(\d+)\.(color\.png|color\.jpg|depth\.png|pose\.txt)$")


class SevenScenesDataset(PreloadedDataset):
    name = "sevenscenes"

    def __init__(self, root: Path, size: Optional[tuple[int, int]] = None, depth_scale: float = 1000.0, scene: str = ""):
        self.root = Path(root)
        self.scene = scene or f"{self.root.parent.name}/{self.root.name}"
        self.depth_scale = check_depth_scale(depth_scale)
        files: dict[str, dict[int, Path]] = {"color": {}, "depth": {}, "pose": {}}
        for p in self.root.iterdir():
            m = _NAME.match(p.name)
            if m:
                files[m.group(2).split(".")[0]][int(m.group(1))] = p
        ids = sorted(files["color"])
        if not ids:
            raise DataFormatError(f"{self.root}: expected frame-XXXXXX.color.png (or .jpg) files, found none")
        for kind, what in (("depth", "frame-XXXXXX.depth.png"), ("pose", "frame-XXXXXX.pose.txt")):
            if sorted(files[kind]) != ids:
                missing = sorted(set(ids) - set(files[kind]))[:3]
                raise DataFormatError(
                    f"{self.root}: expected one {what} per colour frame ({len(ids)} colour frames), got {len(files[kind])}"
                    + (f"; missing frames {missing}" if missing else "")
                )
        self._ids = ids
        self._colors = [files["color"][i] for i in ids]
        self._depths = [files["depth"][i] for i in ids]
        self._poses = np.stack([read_pose_file(files["pose"][i]) for i in ids])
        self._poses[~np.isfinite(self._poses).all(axis=(1, 2))] = np.nan
        k_path = self.root / "camera-intrinsics.txt"
        if not k_path.is_file() and (self.root.parent / "camera-intrinsics.txt").is_file():
            k_path = self.root.parent / "camera-intrinsics.txt"
        K = check_intrinsics(read_matrix(k_path, 3, 3, "3x3 camera intrinsics (camera-intrinsics.txt)"), k_path)
        self._depth_hw = image_size_of(self._depths[0])
        self._color_hw = image_size_of(self._colors[0])
        check_intrinsics_for_size(K, self._depth_hw, k_path)
        self._hw = tuple(size) if size is not None else self._depth_hw
        self._K = intrinsics_for_size(K, self._depth_hw, self._hw)

    def frame(self, index: int) -> Frame:
        image = resize_rgb(read_rgb(self._colors[index], self._color_hw), self._hw)
        depth = read_depth_png(self._depths[index], self.depth_scale, invalid=65535, expected_hw=self._depth_hw)
        depth = resize_depth(depth, self._hw)
        return Frame(index=index, image=image, intrinsics=self._K.copy(), depth=depth, gt_pose=self._poses[index].copy(),
                     name=f"frame-{self._ids[index]:06d}")


@dataclass(frozen=True)
class SevenScenesConfig:
    """The ``dataset=sevenscenes`` node (configs/dataset/sevenscenes.yaml)."""

    root: Optional[str] = setting(None, "the sequence folder, e.g. chess/seq-01 (required)")
    scene: Optional[str] = setting(None, "the name written to metrics.json (default: <parent>/<folder>)")
    height: Optional[int] = setting(None, "common size of colour and depth; null = the depth size", ge=1)
    width: Optional[int] = setting(None, "see height", ge=1)
    depth_scale: float = setting(1000.0, "depth PNG units per metre (millimetres)", gt=0)


def open_sevenscenes(cfg: Any) -> SevenScenesDataset:
    """``dataset=sevenscenes``: root (required), height/width, depth_scale, scene."""
    c = node_from_config(SevenScenesConfig, cfg, "dataset", label="dataset=sevenscenes")
    return SevenScenesDataset(resolve_root({"root": c.root}, "sevenscenes"),
                              size=requested_size({"height": c.height, "width": c.width}),
                              depth_scale=c.depth_scale, scene=c.scene or "")
