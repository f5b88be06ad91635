"""A tiny exactly-linear method and hand-built frames for the scheduler tests.

``CountGrid`` counts back-projected depth pixels per voxel in int64, so integrate and
de-integrate are exact inverses with no rounding: two states are equal or they are not.
"""

from __future__ import annotations

from typing import Any, Mapping, Optional

import numpy as np

from livepose.core.interfaces import Bundle, Deintegrator, Frame, Integrator, MethodParts, Reconstruction

VOXEL = 0.05


class CountGrid(Reconstruction):
    def __init__(self) -> None:
        self.counts: dict[tuple[int, int, int], int] = {}
        self.calls: list[tuple[str, int, tuple[int, ...]]] = []  # (op, bundle_id, frames)

    def add(self, keys: np.ndarray, sign: int) -> None:
        uniq, n = np.unique(keys, axis=0, return_counts=True)
        for key, c in zip(map(tuple, uniq.tolist()), n.tolist()):
            value = self.counts.get(key, 0) + sign * c
            if value:
                self.counts[key] = value
            else:
                self.counts.pop(key, None)

    def extract_mesh(self):
        import trimesh

        keys = np.array(sorted(k for k, v in self.counts.items() if v > 0), dtype=np.float64).reshape(-1, 3)
        centres = (keys + 0.5) * VOXEL
        offsets = np.array([[0, 0, 0], [VOXEL / 2, 0, 0], [0, VOXEL / 2, 0]])
        vertices = (centres[:, None, :] + offsets[None]).reshape(-1, 3)
        faces = np.arange(len(vertices)).reshape(-1, 3)
        return trimesh.Trimesh(vertices=vertices, faces=faces, process=False)

    def state_dict(self) -> dict[str, Any]:
        keys = sorted(self.counts)
        return {"keys": np.array(keys, dtype=np.int64).reshape(-1, 3), "counts": np.array([self.counts[k] for k in keys], np.int64)}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.counts = {tuple(k): int(c) for k, c in zip(state["keys"].tolist(), state["counts"].tolist())}

    def memory_bytes(self) -> int:
        return 32 * len(self.counts)


def _voxels(frame: Frame, pose: np.ndarray) -> np.ndarray:
    h, w = frame.depth.shape
    v, u = np.mgrid[0:h, 0:w]
    z = frame.depth.astype(np.float64)
    ok = z > 0
    pix = np.stack([u[ok], v[ok], np.ones(ok.sum())], axis=0)
    cam = np.linalg.inv(frame.intrinsics) @ pix * z[ok]
    world = pose[:3, :3] @ cam + pose[:3, 3:4]
    return np.floor(world.T / VOXEL).astype(np.int64)


class CountIntegrator(Integrator):
    def integrate(self, reconstruction: CountGrid, bundle: Bundle) -> None:
        reconstruction.calls.append(("+", bundle.bundle_id, tuple(bundle.frame_indices)))
        for frame, pose in zip(bundle.frames, bundle.poses):
            reconstruction.add(_voxels(frame, pose), +1)


class CountDeintegrator(Deintegrator):
    def deintegrate(self, reconstruction: CountGrid, bundle: Bundle) -> None:
        reconstruction.calls.append(("-", bundle.bundle_id, tuple(bundle.frame_indices)))
        for frame, pose in zip(bundle.frames, bundle.poses):
            reconstruction.add(_voxels(frame, pose), -1)


def count_parts(deintegrator: bool = True) -> MethodParts:
    return MethodParts(
        new_reconstruction=CountGrid,
        integrator=CountIntegrator(),
        deintegrator=CountDeintegrator() if deintegrator else None,
        info={"name": "countgrid", "integration": "linear"},
    )


def make_frame(index: int, seed: Optional[int] = None, size: tuple[int, int] = (6, 8)) -> Frame:
    """A small frame whose depth varies per frame (so views land in different voxels)."""
    rng = np.random.default_rng(index if seed is None else seed)
    h, w = size
    depth = rng.uniform(0.8, 2.0, size=(h, w)).astype(np.float32)
    depth[0, 0] = 0.0  # one invalid pixel, as real sensors have
    K = np.array([[4.0, 0, w / 2], [0, 4.0, h / 2], [0, 0, 1]])
    return Frame(index=index, image=np.zeros((h, w, 3), np.uint8), intrinsics=K, depth=depth)


def pose_at(x: float, y: float = 0.0, z: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    """Camera-to-world pose: centre (x, y, z), rotated by ``yaw_deg`` about the world y axis."""
    a = np.radians(yaw_deg)
    pose = np.eye(4)
    pose[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    pose[:3, 3] = [x, y, z]
    return pose


LOST = np.full((4, 4), np.nan)
