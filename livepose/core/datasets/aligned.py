"""Gravity alignment: re-express a scene in a z-up world.

The learned 3D networks (Atlas, NeuralRecon) are trained on z-up rooms (floor below,
walls vertical), but a capture's world frame is whatever its SLAM system chose: the
HoloLens sample's is y-up. ``livepose run align_gravity=true`` rotates the dataset's
ground truth and every pose estimate of the stream by one fixed rotation that takes the
scene's "up" to +z. The metrics do not change under a rotation applied to both the
reconstruction and its ground truth, so runs with and without it compare directly
(up to where the voxel grids fall).

"Up" is estimated from camera orientations alone, so it works for RGB-only captures:
the camera's x axis (image right, OpenCV) is horizontal for a capture held upright,
whatever the pitch, so up is the direction most orthogonal to all x axes (the smallest
eigenvector of sum x x^T), signed to agree with minus the mean camera y axis (image down).
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from livepose.core.datasets.base import Dataset
from livepose.core.errors import DataFormatError
from livepose.core.interfaces import Frame

__all__ = ["estimate_up", "rotation_to_z_up", "GravityAligned", "transform_poses"]


def estimate_up(poses: np.ndarray, source: str = "poses") -> np.ndarray:
    """(3,) unit "up" vector of a capture from its (N, 4, 4) camera-to-world poses (NaN rows skipped)."""
    P = np.asarray(poses, dtype=np.float64)
    ok = np.isfinite(P).all(axis=(1, 2)) if P.ndim == 3 else np.zeros(0, bool)
    if P.ndim != 3 or P.shape[1:] != (4, 4) or ok.sum() < 3:
        raise DataFormatError(f"align_gravity: {source}: need at least 3 valid (4, 4) camera poses, got {int(ok.sum())}")
    x = P[ok, :3, 0]
    y = P[ok, :3, 1]
    w, v = np.linalg.eigh(x.T @ x)
    up = v[:, 0]
    if w[1] < 1e-6 * max(w[2], 1e-12):
        # every x axis is the same direction (a camera that only pitches): fall back to -mean(y)
        up = -y.mean(axis=0)
    elif up @ -y.mean(axis=0) < 0:
        up = -up
    norm = np.linalg.norm(up)
    if not np.isfinite(norm) or norm < 1e-9:
        raise DataFormatError(f"align_gravity: {source}: the camera orientations give no up direction")
    return up / norm


def rotation_to_z_up(up: np.ndarray) -> np.ndarray:
    """(4, 4) world-to-aligned rigid transform: the smallest rotation taking ``up`` to +z."""
    u = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(u, z)
    s, c = np.linalg.norm(axis), float(u @ z)
    if s < 1e-12:
        R = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        k = axis / s
        Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        R = np.eye(3) + s * Kx + (1 - c) * Kx @ Kx
    T = np.eye(4)
    T[:3, :3] = R
    return T


def transform_poses(T: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(..., 4, 4) camera-to-world poses re-expressed in the world ``T`` maps to (NaN stays NaN)."""
    return np.einsum("ij,...jk->...ik", T, np.asarray(poses, dtype=np.float64))


class GravityAligned(Dataset):
    """``base`` with its ground-truth poses and mesh moved by the (4, 4) transform ``T``.

    Images, depth and intrinsics are the base's: only the world frame changes.
    """

    def __init__(self, base: Dataset, T: np.ndarray) -> None:
        self.base = base
        self.T = np.asarray(T, dtype=np.float64)
        self.name = base.name
        self.scene = base.scene
        self._poses = transform_poses(self.T, base.gt_poses)

    def __len__(self) -> int:
        return len(self.base)

    def frame(self, index: int) -> Frame:
        f = self.base.frame(index)
        pose = None if f.gt_pose is None else transform_poses(self.T, f.gt_pose)
        return Frame(index=f.index, image=f.image, intrinsics=f.intrinsics, depth=f.depth, gt_pose=pose, name=f.name)

    def depth(self, index: int) -> tuple[Optional[np.ndarray], np.ndarray]:
        return self.base.depth(index)

    @property
    def gt_poses(self) -> np.ndarray:
        return self._poses.copy()

    @property
    def has_depth(self) -> bool:
        return self.base.has_depth

    @property
    def image_size(self) -> tuple[int, int]:
        return self.base.image_size

    def gt_mesh(self):
        mesh = self.base.gt_mesh()
        if mesh is None:
            return None
        mesh = mesh.copy()
        mesh.apply_transform(self.T)
        return mesh

    def describe(self) -> str:
        return self.base.describe() + " (gravity-aligned)"
