"""Trimming: score only the predicted geometry that some camera saw (as Atlas and NeuralRecon do).

The predicted mesh is rendered into the cameras of the frames used up to t (current
poses) with Open3D's ``RaycastingScene`` (CPU ray casting, no OpenGL), and those depth
maps are re-fused with the core TSDF at the evaluation voxel size; the marching-cubes
mesh of that volume is what gets scored. Surfaces that no camera looked at (a learned
method's hole filling behind walls, geometry outside every frustum) vanish, and the
predicted surface goes through the same fusion as the ground truth.

Speed: between checkpoints only the views whose render changed are re-fused
(:meth:`MeshTrimmer.update`, exact because the core TSDF sums integers); the rays of
all cameras are cast in batches, at a reduced resolution
(``scale``, default 1/4): at 3 m a pixel of a 540 px wide image downscaled 4x covers
about 2.4 cm, still finer than the 4 cm voxels that are fused, so the trimmed mesh
barely changes (docs/evaluation.md has the measurement).
"""

from __future__ import annotations

import time
from typing import Any, Iterator, Optional, Sequence

import numpy as np

from livepose.core.tsdf import TSDFVolume

__all__ = ["Camera", "scaled_camera", "camera_rays", "iter_depths", "render_depths", "MeshTrimmer"]

#: (intrinsics (3, 3), camera-to-world pose (4, 4), (height, width)) of one view
Camera = tuple[np.ndarray, np.ndarray, tuple[int, int]]
#: (intrinsics (3, 3), camera-to-world pose (4, 4), rendered depth (H, W)) of a fused view
Camera_depth = tuple[np.ndarray, np.ndarray, np.ndarray]


def scaled_camera(K: np.ndarray, hw: tuple[int, int], scale: float) -> tuple[np.ndarray, tuple[int, int]]:
    """Intrinsics and size of an image resized by ``scale`` (pixel centres kept aligned)."""
    if scale == 1.0:
        return np.asarray(K, dtype=np.float64), (int(hw[0]), int(hw[1]))
    h, w = max(1, int(round(hw[0] * scale))), max(1, int(round(hw[1] * scale)))
    sy, sx = h / hw[0], w / hw[1]
    out = np.array(K, dtype=np.float64, copy=True)
    out[0, 0] *= sx
    out[0, 2] = (out[0, 2] + 0.5) * sx - 0.5
    out[1, 1] *= sy
    out[1, 2] = (out[1, 2] + 0.5) * sy - 0.5
    return out, (h, w)


def camera_rays(K: np.ndarray, pose: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """(H*W, 6) float32 rays (origin, direction) in world coordinates, one per pixel centre.

    Directions have camera-z component 1, so a hit distance is the pixel's z-depth.
    ``pose`` is camera-to-world (metres, OpenCV axes: x right, y down, z forward).
    """
    h, w = hw
    v, u = np.mgrid[0:h, 0:w]
    x = (u.reshape(-1) - K[0, 2]) / K[0, 0]
    y = (v.reshape(-1) - K[1, 2]) / K[1, 1]
    dirs_cam = np.stack([x, y, np.ones_like(x)], axis=1)
    R, c = pose[:3, :3], pose[:3, 3]
    dirs = dirs_cam @ R.T
    rays = np.empty((h * w, 6), dtype=np.float32)
    rays[:, :3] = c
    rays[:, 3:] = dirs
    return rays


def iter_depths(mesh: Any, cameras: Sequence[Camera], batch_rays: int = 2_000_000) -> Iterator[np.ndarray]:
    """Yield, per camera, ``mesh`` (trimesh) rendered as (H, W) float32 z-depth, 0 = no hit.

    One ``RaycastingScene`` is built; rays of several cameras are cast together, at most
    ``batch_rays`` at a time.
    """
    if len(cameras) == 0:
        return
    if len(mesh.faces) == 0:
        for _, _, hw in cameras:
            yield np.zeros(hw, dtype=np.float32)
        return
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(mesh.faces, dtype=np.uint32)),
    )
    per_batch = max(1, batch_rays // max(h * w for _, _, (h, w) in cameras))
    for b in range(0, len(cameras), per_batch):
        chunk = cameras[b : b + per_batch]
        rays = np.concatenate([camera_rays(K, P, hw) for K, P, hw in chunk])
        t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        t_hit = np.where(np.isfinite(t_hit), t_hit, 0.0).astype(np.float32)
        start = 0
        for _, _, (h, w) in chunk:
            yield t_hit[start : start + h * w].reshape(h, w)
            start += h * w


def render_depths(mesh: Any, cameras: Sequence[Camera]) -> list[np.ndarray]:
    """``mesh`` rendered into every camera: a list of (H, W) float32 z-depths, 0 = no hit."""
    return list(iter_depths(mesh, cameras))


class MeshTrimmer:
    """Render-and-refuse trimming with the evaluation's TSDF parameters.

    Args:
        voxel_size, trunc_voxels, max_depth: as the live ground truth (so the predicted
            surface is fused exactly like the GT depth).
        scale: render resolution relative to each frame (1 = full size).
        batch_rays: cast at most this many rays in one call (bounds memory).
    """

    def __init__(self, voxel_size: float = 0.04, trunc_voxels: float = 3.0, max_depth: float = 3.0, scale: float = 0.25, batch_rays: int = 2_000_000) -> None:
        if not 0 < scale <= 1:
            raise ValueError(f"trim scale: expected 0 < scale <= 1, got {scale}")
        self.voxel_size, self.trunc_voxels, self.max_depth = float(voxel_size), float(trunc_voxels), float(max_depth)
        self.scale = float(scale)
        self.batch_rays = int(batch_rays)
        self.last_timing: dict[str, float] = {}
        self._volume: Optional[TSDFVolume] = None
        #: view key -> (K, pose, rendered depth) currently fused in the incremental volume
        self._fused: dict[int, Camera_depth] = {}
        self._mesh = None

    def _new_volume(self) -> TSDFVolume:
        return TSDFVolume(voxel_size=self.voxel_size, trunc_voxels=self.trunc_voxels, max_depth=self.max_depth, color=False)

    def cameras(self, intrinsics: Sequence[np.ndarray], poses: Sequence[np.ndarray], sizes: Sequence[tuple[int, int]]) -> list[Camera]:
        """The render cameras at this trimmer's scale."""
        out = []
        for K, P, hw in zip(intrinsics, poses, sizes):
            Ks, hws = scaled_camera(K, hw, self.scale)
            out.append((Ks, np.asarray(P, dtype=np.float64), hws))
        return out

    def trim(self, mesh: Any, cameras: Sequence[Camera]):  # -> trimesh.Trimesh
        """The part of ``mesh`` the ``cameras`` (already scaled, see :meth:`cameras`) see, re-fused."""
        t0 = time.perf_counter()
        vol = self._new_volume()
        render_s = fuse_s = 0.0
        depths = iter_depths(mesh, cameras, self.batch_rays)
        for K, P, _ in cameras:
            r0 = time.perf_counter()
            depth = next(depths)
            r1 = time.perf_counter()
            if depth.any():
                vol.integrate(depth, K, P)
            render_s += r1 - r0
            fuse_s += time.perf_counter() - r1
        m0 = time.perf_counter()
        out = vol.extract_mesh()
        self.last_timing = {
            "render_ms": 1000 * render_s,
            "fuse_ms": 1000 * fuse_s,
            "mesh_ms": 1000 * (time.perf_counter() - m0),
            "total_ms": 1000 * (time.perf_counter() - t0),
        }
        return out

    def update(self, mesh: Any, views: dict[int, Camera]):  # -> trimesh.Trimesh
        """Incremental :meth:`trim`: the same mesh, re-fusing only the views whose render changed.

        Every view in ``views`` (key: frame index; cameras already scaled) is rendered
        again, which is cheap; only a view whose render, intrinsics or pose differ from
        what is fused is de-integrated (old depth, old pose) and re-integrated, and views
        that left ``views`` are de-integrated. The core TSDF sums integers, so the
        volume equals :meth:`trim`'s from-scratch fusion exactly (tests/test_trim.py);
        for the same reason nothing of it needs saving for a resume (:meth:`reset`).
        """
        t0 = time.perf_counter()
        if self._volume is None:
            self._volume = self._new_volume()
        vol, fused = self._volume, self._fused
        keys = sorted(views)
        cams = [views[k] for k in keys]
        render_s = fuse_s = 0.0
        n_refused = 0
        depths = iter_depths(mesh, cams, self.batch_rays)
        for key, (K, P, _) in zip(keys, cams):
            r0 = time.perf_counter()
            depth = next(depths)
            r1 = time.perf_counter()
            render_s += r1 - r0
            old = fused.get(key)
            if old is not None and np.array_equal(old[1], P) and np.array_equal(old[0], K) and np.array_equal(old[2], depth):
                continue
            if old is not None and old[2].any():
                vol.deintegrate(old[2], old[0], old[1])
            if depth.any():
                vol.integrate(depth, K, P)
            fused[key] = (np.array(K, dtype=np.float64), np.array(P, dtype=np.float64), depth)
            n_refused += 1
            fuse_s += time.perf_counter() - r1
        f0 = time.perf_counter()
        for key in [k for k in fused if k not in views]:
            K, P, depth = fused.pop(key)
            if depth.any():
                vol.deintegrate(depth, K, P)
            n_refused += 1
        fuse_s += time.perf_counter() - f0
        m0 = time.perf_counter()
        if n_refused or self._mesh is None:
            self._mesh = vol.extract_mesh()
        self.last_timing = {
            "render_ms": 1000 * render_s,
            "fuse_ms": 1000 * fuse_s,
            "mesh_ms": 1000 * (time.perf_counter() - m0),
            "total_ms": 1000 * (time.perf_counter() - t0),
            "n_refused": n_refused,
        }
        return self._mesh

    def reset(self) -> None:
        """Forget the incremental volume; the next :meth:`update` fuses every view."""
        self._volume, self._fused, self._mesh = None, {}, None
