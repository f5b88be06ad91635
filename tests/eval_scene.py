"""A tiny synthetic scene for the evaluation tests: a room with a box, depth rendered by ray casting.

Kept small (64x48 depth, a dozen frames) so the live-GT and trimming tests run in seconds.
"""

from __future__ import annotations

import numpy as np
import trimesh

from livepose.core.datasets.base import Dataset
from livepose.core.interfaces import Frame

H, W = 48, 64
K = np.array([[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]])


def room_mesh() -> trimesh.Trimesh:
    """A 4 x 4 x 2.4 m room (floor at y = 1.2, OpenCV-style y down) with a 0.6 m box in it."""
    room = trimesh.creation.box(extents=(4.0, 2.4, 4.0))
    box = trimesh.creation.box(extents=(0.6, 0.6, 0.6))
    box.apply_translation((0.8, 0.9, 1.0))
    return trimesh.util.concatenate([room, box])


def look_pose(centre, yaw_rad: float) -> np.ndarray:
    """Camera-to-world (OpenCV axes) at ``centre`` looking along +z rotated by ``yaw`` about y."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    pose = np.eye(4)
    pose[:3, :3] = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    pose[:3, 3] = centre
    return pose


def trajectory(n: int = 12, yaw_span: float = 1.2) -> np.ndarray:
    """(n, 4, 4) poses: a short walk along x while turning (all looking towards +z)."""
    return np.stack([look_pose((-0.6 + 1.2 * i / max(1, n - 1), 0.0, -0.5), -yaw_span / 2 + yaw_span * i / max(1, n - 1)) for i in range(n)])


def render(mesh: trimesh.Trimesh, pose: np.ndarray, k: np.ndarray = K, hw=(H, W)) -> np.ndarray:
    from livepose.core.evaluation.trim import render_depths

    return render_depths(mesh, [(k, pose, hw)])[0]


class SceneDataset(Dataset):
    """Frames of :func:`room_mesh` seen from :func:`trajectory`, GT depth by ray casting."""

    name = "evalscene"
    scene = "room"

    def __init__(self, n: int = 12, mesh: trimesh.Trimesh | None = None, poses: np.ndarray | None = None) -> None:
        self.mesh = room_mesh() if mesh is None else mesh
        self._poses = trajectory(n) if poses is None else poses
        self.reads = 0

    def __len__(self) -> int:
        return len(self._poses)

    def frame(self, index: int) -> Frame:
        self.reads += 1
        depth = render(self.mesh, self._poses[index])
        return Frame(index=index, image=np.zeros((H, W, 3), np.uint8), intrinsics=K.copy(), depth=depth, gt_pose=self._poses[index].copy())

    @property
    def gt_poses(self) -> np.ndarray:
        return self._poses.copy()
