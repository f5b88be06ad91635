"""``dataset=synthetic``: procedural textured rooms rendered on the fly (the built-in default).

Exact depth, exact poses and the full ground-truth mesh make it the reference scene
for tests and the demo; ``dataset.scene=N`` picks the room, ``dataset.seed`` varies it.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

from livepose.core.datasets.base import PreloadedDataset
from livepose.core.datasets.synthetic.room import Room, make_room
from livepose.core.datasets.synthetic.trajectory import handheld_trajectory
from livepose.core.errors import ConfigError
from livepose.core.interfaces import Frame
from livepose.core.validation import node_from_config, setting

__all__ = ["SyntheticDataset", "open_synthetic", "synthetic_intrinsics"]


def synthetic_intrinsics(height: int, width: int, hfov_deg: float) -> np.ndarray:
    """(3, 3) pinhole with square pixels and the principal point at the image centre."""
    fx = (width / 2.0) / np.tan(np.deg2rad(hfov_deg) / 2.0)
    return np.array([[fx, 0.0, (width - 1) / 2.0], [0.0, fx, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


@functools.lru_cache(maxsize=4)
def _textures(seed: int, scene: int) -> np.ndarray:
    """The room's material textures (shared by every open copy of the same room)."""
    from livepose.core.datasets.synthetic.textures import make_textures

    tex = make_textures(np.random.default_rng([seed, scene, 3]))
    tex.flags.writeable = False
    return tex


class SyntheticDataset(PreloadedDataset):
    """One procedural room and a handheld camera path through it (30 Hz by default).

    Args:
        scene: room number; every number is a different room.
        seed: varies room, textures and path together.
        height, width: image size (default 240 x 320).
        n_frames: sequence length.
        loops: how many times round the room (> 1 gives the revisit that closes a loop).
        hfov_deg: horizontal field of view.
    """

    name = "synthetic"
    #: poses are exact by construction: no convention check (it would render frames at open)
    check_pose_conventions = False

    def __init__(self, scene: int = 0, seed: int = 0, height: int = 240, width: int = 320, n_frames: int = 400,
                 fps: float = 30.0, loops: float = 1.25, hfov_deg: float = 65.0):
        if n_frames < 2:
            raise ConfigError(f"dataset.n_frames must be >= 2, got {n_frames}")
        if height < 8 or width < 8:
            raise ConfigError(f"dataset.height and dataset.width must be >= 8, got {height} x {width}")
        if not 0.1 <= loops <= 10:
            raise ConfigError(f"dataset.loops must be in [0.1, 10], got {loops}")
        if not (math.isfinite(fps) and fps > 0):
            raise ConfigError(f"dataset.fps must be a finite frame rate > 0, got {fps}")
        if not 0 < hfov_deg < 180:
            raise ConfigError(f"dataset.hfov_deg must be in (0, 180) degrees, got {hfov_deg}")
        self.scene_index = int(scene)
        self.seed = int(seed)
        self.scene = f"room{self.scene_index}" + (f"-seed{self.seed}" if self.seed else "")
        self._hw = (int(height), int(width))
        self.fps = float(fps)
        self.room: Room = make_room(self.scene_index, self.seed)
        self._poses = handheld_trajectory(self.room, int(n_frames), self.fps, float(loops), seed=self.seed * 1000 + self.scene_index)
        self._K = synthetic_intrinsics(*self._hw, hfov_deg)
        self._renderer = None

    @property
    def renderer(self):
        """The RaycastingScene renderer, built on first use (textures take ~0.2 s)."""
        if self._renderer is None:
            from livepose.core.datasets.synthetic.render import SceneRenderer
            W, D, Hc = self.room.size
            lights = np.array([[W / 3, D / 2, Hc - 0.05, 0.45], [2 * W / 3, D / 2, Hc - 0.05, 0.45]])
            textures = _textures(self.seed, self.scene_index)
            self._renderer = SceneRenderer(self.room.vertices, self.room.faces, self.room.materials, textures, lights, seed=self.seed)
        return self._renderer

    @property
    def intrinsics(self) -> np.ndarray:
        return self._K.copy()

    def render(self, pose: np.ndarray, K: Optional[np.ndarray] = None, size: Optional[tuple[int, int]] = None):
        """RGB uint8 (H, W, 3) and depth float32 (H, W) metres for any 4x4 camera-to-world pose."""
        hw = size or self._hw
        K = self._K if K is None else K
        return self.renderer.render(np.asarray(pose, dtype=np.float64), K, hw[0], hw[1])

    def frame(self, index: int) -> Frame:
        pose = self._poses[index]
        rgb, depth = self.render(pose)
        return Frame(index=index, image=rgb, intrinsics=self._K.copy(), depth=depth, gt_pose=pose.copy(), name=f"{index:06d}")

    def gt_mesh(self):
        """The whole room (walls, floor, ceiling, furniture) as a trimesh, with face colours."""
        import trimesh

        rng = np.random.default_rng([self.seed, self.scene_index, 3])
        palette = (rng.uniform(0.2, 0.9, (int(self.room.materials.max()) + 1, 3)) * 255).astype(np.uint8)
        colors = np.concatenate([palette[self.room.materials], np.full((len(self.room.faces), 1), 255, np.uint8)], axis=1)
        return trimesh.Trimesh(self.room.vertices.copy(), self.room.faces.copy(), face_colors=colors, process=False)


@dataclass(frozen=True)
class SyntheticConfig:
    """The ``dataset=synthetic`` node (configs/dataset/synthetic.yaml)."""

    scene: int = setting(0, "room number: every number is a different room", ge=0)
    seed: int = setting(0, "varies room, textures and camera path together", ge=0)
    height: int = setting(240, "image height in pixels", ge=8)
    width: int = setting(320, "image width in pixels", ge=8)
    n_frames: int = setting(400, "sequence length", ge=2)
    fps: float = setting(30.0, "frame rate of the camera path", gt=0)
    loops: float = setting(1.25, "laps round the room; > 1 revisits the start", ge=0.1, le=10)
    hfov_deg: float = setting(65.0, "horizontal field of view in degrees", gt=0, lt=180)


def open_synthetic(cfg: Any) -> SyntheticDataset:
    """``dataset=synthetic``: keys scene, seed, height, width, n_frames, fps, loops, hfov_deg (each checked)."""
    c = node_from_config(SyntheticConfig, cfg, "dataset", label="dataset=synthetic")
    return SyntheticDataset(scene=c.scene, seed=c.seed, height=c.height, width=c.width, n_frames=c.n_frames,
                            fps=c.fps, loops=c.loops, hfov_deg=c.hfov_deg)
