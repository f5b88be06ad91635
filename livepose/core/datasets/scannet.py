"""ScanNet scenes as the SensReader tool exports them (``dataset=scannet``).

Layout of ``root`` (one scene, e.g. ``scans/scene0000_00``)::

    color/<i>.jpg                      1296x968 RGB
    depth/<i>.png                      640x480 uint16 millimetres, 0 = invalid
    pose/<i>.txt                       4x4 camera-to-world; -inf entries = tracking lost
    intrinsic/intrinsic_color.txt      4x4 (the 3x3 in its top-left corner)
    intrinsic/intrinsic_depth.txt      4x4

Frame i is the i-th file in numeric order. Colour and depth are brought to one size
(default: the depth size) with the chosen intrinsics scaled to it. A LivePose pose
stream for the scene (``<root>/livepose_poses.txt`` or ``dataset.livepose_file``) is
offered to ``posestream=livepose`` when ``posestream.file`` is not set.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Optional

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
    require_dir,
    requested_size,
    resize_depth,
    resize_rgb,
    resolve_root,
)
from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.interfaces import Frame
from livepose.core.validation import node_from_config, setting


def _numbered(folder: Path, ext: tuple[str, ...], what: str) -> dict[int, Path]:
    """{frame number: path} for files named <number><ext>; anything else is an error."""
    out: dict[int, Path] = {}
    for p in folder.iterdir():
        if p.suffix.lower() not in ext:
            continue
        try:
            out[int(p.stem)] = p
        except ValueError:
            raise DataFormatError(f"{p}: expected {what} named <frame number>{ext[0]}, got {p.name!r}") from None
    if not out:
        raise DataFormatError(f"{folder}: expected {what} files (*{ext[0]}), found none")
    return out


class ScanNetDataset(PreloadedDataset):
    name = "scannet"

    def __init__(self, root: Path, size: Optional[tuple[int, int]] = None, intrinsics_from: str = "color",
                 depth_scale: float = 1000.0, livepose_file: Optional[str] = None, scene: str = ""):
        self.root = Path(root)
        self.scene = scene or self.root.name
        self.depth_scale = check_depth_scale(depth_scale)
        colors = _numbered(require_dir(self.root / "color", "color/ with <i>.jpg frames"), (".jpg", ".jpeg", ".png"), "colour frames")
        depths = _numbered(require_dir(self.root / "depth", "depth/ with <i>.png frames"), (".png",), "depth frames")
        poses = _numbered(require_dir(self.root / "pose", "pose/ with <i>.txt camera-to-world matrices"), (".txt",), "pose files")
        ids = sorted(colors)
        for folder, other in (("depth", depths), ("pose", poses)):
            if sorted(other) != ids:
                missing = sorted(set(ids) - set(other))[:3]
                extra = sorted(set(other) - set(ids))[:3]
                raise DataFormatError(
                    f"{self.root / folder}: expected one file per colour frame ({len(ids)} in color/), got {len(other)}"
                    + (f"; missing {missing}" if missing else "") + (f"; extra {extra}" if extra else "")
                )
        self._ids = ids
        self._colors = [colors[i] for i in ids]
        self._depths = [depths[i] for i in ids]
        self._poses = np.stack([read_pose_file(poses[i], "a 4x4 camera-to-world pose (-inf = lost)") for i in ids])
        self._poses[~np.isfinite(self._poses).all(axis=(1, 2))] = np.nan  # lost: non-finite throughout
        kc_path = self.root / "intrinsic" / "intrinsic_color.txt"
        kd_path = self.root / "intrinsic" / "intrinsic_depth.txt"
        K_color = check_intrinsics(read_matrix(kc_path, 4, 4, "the 4x4 colour intrinsics"), kc_path)
        K_depth = check_intrinsics(read_matrix(kd_path, 4, 4, "the 4x4 depth intrinsics"), kd_path)
        self._color_hw = image_size_of(self._colors[0])
        self._depth_hw = image_size_of(self._depths[0])
        check_intrinsics_for_size(K_color, self._color_hw, kc_path)
        check_intrinsics_for_size(K_depth, self._depth_hw, kd_path)
        self._hw = tuple(size) if size is not None else self._depth_hw
        if intrinsics_from == "color":
            self._K = intrinsics_for_size(K_color, self._color_hw, self._hw)
        elif intrinsics_from == "depth":
            self._K = intrinsics_for_size(K_depth, self._depth_hw, self._hw)
        else:
            raise ConfigError(f"dataset.intrinsics_from must be 'color' or 'depth', got {intrinsics_from!r}")
        lp = Path(livepose_file) if livepose_file else self.root / "livepose_poses.txt"
        if not lp.is_absolute():
            lp = self.root / lp
        if livepose_file and not lp.is_file():
            raise DataFormatError(f"{lp}: missing LivePose pose-stream file (dataset.livepose_file)")
        #: the scene's LivePose pose stream, when it has one (posestream=livepose falls back to it)
        self.livepose_stream_path: Optional[Path] = lp if lp.is_file() else None

    def frame(self, index: int) -> Frame:
        image = resize_rgb(read_rgb(self._colors[index], self._color_hw), self._hw)
        depth = resize_depth(read_depth_png(self._depths[index], self.depth_scale, expected_hw=self._depth_hw), self._hw)
        return Frame(index=index, image=image, intrinsics=self._K.copy(), depth=depth, gt_pose=self._poses[index].copy(), name=str(self._ids[index]))


@dataclass(frozen=True)
class ScanNetConfig:
    """The ``dataset=scannet`` node (configs/dataset/scannet.yaml)."""

    root: Optional[str] = setting(None, "the scene folder, e.g. scans/scene0000_00 (required)")
    scene: Optional[str] = setting(None, "the name written to metrics.json (default: the folder name)")
    height: Optional[int] = setting(None, "common size of colour and depth; null = the depth size (640x480)", ge=1)
    width: Optional[int] = setting(None, "see height", ge=1)
    intrinsics_from: Literal["color", "depth"] = setting("color", "which intrinsics file is scaled to the common size")
    depth_scale: float = setting(1000.0, "depth PNG units per metre (millimetres)", gt=0)
    livepose_file: Optional[str] = setting(None, "the scene's LivePose pose stream (default: <root>/livepose_poses.txt when present)")


def open_scannet(cfg: Any) -> ScanNetDataset:
    """``dataset=scannet``: root (required), height/width, intrinsics_from, depth_scale, livepose_file."""
    c = node_from_config(ScanNetConfig, cfg, "dataset", label="dataset=scannet")
    return ScanNetDataset(
        resolve_root({"root": c.root}, "scannet"),
        size=requested_size({"height": c.height, "width": c.width}),
        intrinsics_from=c.intrinsics_from,
        depth_scale=c.depth_scale,
        livepose_file=c.livepose_file or None,
        scene=c.scene or "",
    )
