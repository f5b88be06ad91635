"""Render RGB and exact depth of a textured triangle scene with Open3D's RaycastingScene.

Open3D finds the first hit of each pixel's ray (triangle id, ray parameter); two small
numba kernels build the rays and shade the hits: the colour is a bilinear lookup in the
hit triangle's material texture, box-mapped from the world hit point onto the plane the
triangle faces most, times a view-independent Lambert term from two ceiling lights (so
every view sees the same surface colour: photometric stereo stays consistent).
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Optional

import numba
import numpy as np

from livepose.core.datasets.synthetic.textures import TEXEL_M

INVALID_ID = np.uint32(0xFFFFFFFF)


@numba.njit(cache=True, fastmath=True, nogil=True)
def _make_rays(K_inv: np.ndarray, R: np.ndarray, origin: np.ndarray, rays: np.ndarray, row0: int, row1: int) -> None:
    """Fill rows row0..row1 of the (H, W, 6) float32 rays; direction has camera z = 1,
    so the hit parameter is the z-depth."""
    W = rays.shape[1]
    for v in range(row0, row1):
        for u in range(W):
            x = K_inv[0, 0] * u + K_inv[0, 1] * v + K_inv[0, 2]
            y = K_inv[1, 1] * v + K_inv[1, 2]
            rays[v, u, 0] = origin[0]
            rays[v, u, 1] = origin[1]
            rays[v, u, 2] = origin[2]
            rays[v, u, 3] = R[0, 0] * x + R[0, 1] * y + R[0, 2]
            rays[v, u, 4] = R[1, 0] * x + R[1, 1] * y + R[1, 2]
            rays[v, u, 5] = R[2, 0] * x + R[2, 1] * y + R[2, 2]


@numba.njit(cache=True, fastmath=True, nogil=True)
def _shade(
    rays: np.ndarray,
    t_hit: np.ndarray,
    prim: np.ndarray,
    tri_normal: np.ndarray,
    tri_axis: np.ndarray,
    tri_material: np.ndarray,
    tex_offset: np.ndarray,
    textures: np.ndarray,
    lights: np.ndarray,
    ambient: float,
    rgb: np.ndarray,
    depth: np.ndarray,
    row0: int,
    row1: int,
) -> None:
    """Shade rows row0..row1 into ``rgb`` (H, W, 3) uint8 and ``depth`` (H, W) float32."""
    W = t_hit.shape[1]
    S = textures.shape[1]
    inv_texel = 1.0 / TEXEL_M
    n_lights = lights.shape[0]
    for v in range(row0, row1):
        for u in range(W):
            p_id = prim[v, u]
            t = t_hit[v, u]
            if p_id == 0xFFFFFFFF or not np.isfinite(t):
                depth[v, u] = 0.0
                rgb[v, u, 0] = 0
                rgb[v, u, 1] = 0
                rgb[v, u, 2] = 0
                continue
            depth[v, u] = t
            dx, dy, dz = rays[v, u, 3], rays[v, u, 4], rays[v, u, 5]
            px = rays[v, u, 0] + t * dx
            py = rays[v, u, 1] + t * dy
            pz = rays[v, u, 2] + t * dz
            nx, ny, nz = tri_normal[p_id, 0], tri_normal[p_id, 1], tri_normal[p_id, 2]
            if nx * dx + ny * dy + nz * dz > 0:  # face the camera
                nx, ny, nz = -nx, -ny, -nz
            ax = tri_axis[p_id]
            if ax == 0:
                a, b = py, pz
            elif ax == 1:
                a, b = px, pz
            else:
                a, b = px, py
            m = tri_material[p_id]
            fu = a * inv_texel + tex_offset[m, 0]
            fv = b * inv_texel + tex_offset[m, 1]
            iu = int(np.floor(fu))
            iv = int(np.floor(fv))
            wu = fu - iu
            wv = fv - iv
            u0 = iu % S
            v0 = iv % S
            u1 = (u0 + 1) % S
            v1 = (v0 + 1) % S
            light = ambient
            for k in range(n_lights):
                lx = lights[k, 0] - px
                ly = lights[k, 1] - py
                lz = lights[k, 2] - pz
                d2 = lx * lx + ly * ly + lz * lz
                inv = 1.0 / np.sqrt(d2)
                c = (nx * lx + ny * ly + nz * lz) * inv
                if c > 0:
                    light += lights[k, 3] * c / (1.0 + 0.08 * d2)
            for ch in range(3):
                col = (
                    textures[m, v0, u0, ch] * (1 - wu) * (1 - wv)
                    + textures[m, v0, u1, ch] * wu * (1 - wv)
                    + textures[m, v1, u0, ch] * (1 - wu) * wv
                    + textures[m, v1, u1, ch] * wu * wv
                )
                val = col * light
                if val > 255.0:
                    val = 255.0
                rgb[v, u, ch] = np.uint8(val + 0.5)


class SceneRenderer:
    """RaycastingScene over one triangle soup with per-triangle materials.

    Args:
        vertices: (V, 3) world coordinates, metres.
        faces: (F, 3) vertex indices.
        materials: (F,) texture index of every triangle.
        textures: (M, S, S, 3) RGB in [0, 1], periodic (stored as uint8 to stay in cache).
        lights: (L, 4) point lights: x, y, z, intensity.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, materials: np.ndarray, textures: np.ndarray, lights: np.ndarray, ambient: float = 0.35, seed: int = 0):
        import open3d as o3d

        self._o3c = o3d.core
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.uint32)),
        )
        tri = vertices[faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        self.tri_normal = np.ascontiguousarray(n, dtype=np.float32)
        self.tri_axis = np.ascontiguousarray(np.argmax(np.abs(n), axis=1), dtype=np.int32)
        self.tri_material = np.ascontiguousarray(materials, dtype=np.int32)
        self.textures = np.ascontiguousarray(np.clip(np.asarray(textures) * 255.0 + 0.5, 0, 255).astype(np.uint8))
        rng = np.random.default_rng([seed, 5])
        self.tex_offset = rng.uniform(0, textures.shape[1], (textures.shape[0], 2)).astype(np.float32)
        self.lights = np.ascontiguousarray(lights, dtype=np.float32)
        self.ambient = float(ambient)

    def render(self, pose: np.ndarray, K: np.ndarray, height: int, width: int, timings: Optional[dict] = None) -> tuple[np.ndarray, np.ndarray]:
        """RGB (H, W, 3) uint8 and z-depth (H, W) float32 metres (0 = no hit) for one view.

        ``pose`` is 4x4 camera-to-world (metres, OpenCV axes); ``K`` the (3, 3) intrinsics.
        ``timings``, when given, receives the seconds spent on rays, ray casting and shading.
        """
        t0 = time.perf_counter()
        H, W = int(height), int(width)
        K_inv = np.linalg.inv(np.asarray(K, dtype=np.float64))
        R = np.ascontiguousarray(pose[:3, :3], dtype=np.float64)
        origin = np.ascontiguousarray(pose[:3, 3], dtype=np.float64)
        rays = np.empty((H, W, 6), dtype=np.float32)
        self._rows(lambda a, b: _make_rays(K_inv, R, origin, rays, a, b), H)
        t1 = time.perf_counter()
        hits = self.scene.cast_rays(self._o3c.Tensor.from_numpy(rays))
        t_hit = hits["t_hit"].numpy()
        prim = hits["primitive_ids"].numpy()
        t2 = time.perf_counter()
        rgb = np.empty((H, W, 3), dtype=np.uint8)
        depth = np.empty((H, W), dtype=np.float32)
        args = (rays, t_hit, prim, self.tri_normal, self.tri_axis, self.tri_material, self.tex_offset, self.textures, self.lights, self.ambient, rgb, depth)
        self._rows(lambda a, b: _shade(*args, a, b), H)
        if timings is not None:
            t3 = time.perf_counter()
            timings["rays_s"] = timings.get("rays_s", 0.0) + (t1 - t0)
            timings["raycast_s"] = timings.get("raycast_s", 0.0) + (t2 - t1)
            timings["shade_s"] = timings.get("shade_s", 0.0) + (t3 - t2)
        return rgb, depth

    def _rows(self, job, H: int) -> None:
        """Run ``job(row0, row1)`` over row blocks on a small thread pool (the kernels drop
        the GIL). Plain threads, not numba's OpenMP pool: its spinning workers would
        steal the cores Open3D's ray caster needs right after."""
        n = self._n_threads
        if n <= 1 or H < 64:
            job(0, H)
            return
        bounds = np.linspace(0, H, n + 1).astype(int)
        futures = [self._pool().submit(job, int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]
        for fut in futures:
            fut.result()

    _n_threads = max(1, min(4, os.cpu_count() or 1))
    _executor = None

    @classmethod
    def _pool(cls):
        if cls._executor is None:
            cls._executor = ThreadPoolExecutor(max_workers=cls._n_threads, thread_name_prefix="livepose-render")
        return cls._executor
