"""Small scenes for the SLAM tests: a square loop in a synthetic room, and bad inputs.

Everything renders at low resolution so a whole SLAM run takes a second or two.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from livepose.core.datasets.base import Dataset
from livepose.core.datasets.synthetic import SyntheticDataset
from livepose.core.datasets.synthetic.room import MAX_FURNITURE_DEPTH
from livepose.core.datasets.synthetic.trajectory import look_rotation
from livepose.core.interfaces import Frame


def square_loop(room, n_frames: int, laps: float = 1.15, height: float = 1.45, pitch_deg: float = -12.0) -> np.ndarray:
    """(n, 4, 4) camera-to-world poses walking a square round the room's centre, looking outward.

    ``laps`` > 1 walks past the start again: the end of the sequence revisits its start.
    """
    W, D, _ = room.size
    c = np.array([W / 2, D / 2])
    r_out = min(W, D) / 2 - MAX_FURNITURE_DEPTH - 0.45
    r_in = room.center_radius + 0.45
    h = float(np.clip(0.5 * (r_in + r_out / np.sqrt(2)), r_in, r_out / np.sqrt(2)))
    corners = c + h * np.array([[1, 1], [-1, 1], [-1, -1], [1, -1], [1, 1]], dtype=float)
    s = np.linspace(0.0, laps, n_frames) % 1.0 * 4.0
    k = np.minimum(s.astype(int), 3)
    xy = corners[k] + (s - k)[:, None] * (corners[k + 1] - corners[k])
    out = xy - c
    yaw = np.arctan2(out[:, 1], out[:, 0])
    yaw = np.unwrap(yaw)
    pitch = np.deg2rad(pitch_deg)
    forward = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.full(n_frames, np.sin(pitch))], axis=1)
    poses = np.tile(np.eye(4), (n_frames, 1, 1))
    poses[:, :3, :3] = look_rotation(forward, np.zeros(n_frames))
    poses[:, :3, 3] = np.column_stack([xy, np.full(n_frames, height)])
    return poses


#: 78 frames per lap: 9 cm and 4.6 degrees per frame, like the hololens sample
FRAMES_PER_LAP = 78


class SquareRoom(SyntheticDataset):
    """Synthetic room 0 rendered along :func:`square_loop` (exact depth), :data:`FRAMES_PER_LAP`
    frames per lap unless ``laps`` says otherwise (a shorter sequence walks part of the square)."""

    def __init__(self, n_frames: int = 90, height: int = 120, width: int = 160, laps: Optional[float] = None, scene: int = 0):
        super().__init__(scene=scene, height=height, width=width, n_frames=n_frames)
        self._poses = square_loop(self.room, n_frames, n_frames / FRAMES_PER_LAP if laps is None else laps)
        self.scene = f"square{scene}-{n_frames}"


class Wrapped(Dataset):
    """A dataset seen through a function of its frames (bad-input variants)."""

    def __init__(self, base: Dataset, change=None, has_depth: Optional[bool] = None, gt: Optional[np.ndarray] = None):
        self.base = base
        self.change = change
        self._has_depth = has_depth
        self._gt = gt
        self.name = base.name
        self.scene = base.scene + "-wrapped"
        self.read: list[int] = []

    def __len__(self) -> int:
        return len(self.base)

    def frame(self, index: int) -> Frame:
        self.read.append(index)
        f = self.base.frame(index)
        if self._gt is not None:
            f.gt_pose = self._gt[index].copy()
        return self.change(f) if self.change is not None else f

    @property
    def gt_poses(self) -> np.ndarray:
        return self.base.gt_poses if self._gt is None else self._gt.copy()

    @property
    def has_depth(self) -> bool:
        return self.base.has_depth if self._has_depth is None else self._has_depth

    @property
    def image_size(self) -> tuple[int, int]:
        return self.base.image_size


def without_depth(f: Frame) -> Frame:
    f.depth = None
    return f


def zero_depth(f: Frame) -> Frame:
    f.depth = np.zeros_like(f.depth)
    return f


def sensor_noise(f: Frame, sigma: float = 0.003) -> Frame:
    """Depth noise like a structured-light sensor's: sigma * z^2 per pixel (Kinect: about 0.003)."""
    rng = np.random.default_rng([7, f.index])
    z = f.depth
    f.depth = (z + rng.normal(0.0, sigma, z.shape) * z * z).astype(np.float32)
    return f


def textureless(f: Frame) -> Frame:
    """A blank wall: one grey everywhere, a valid depth of 2 m."""
    f.image = np.full_like(f.image, 128)
    f.depth = np.full_like(f.depth, 2.0)
    return f
