"""Trimming: score only the predicted geometry that some camera saw (as Atlas and NeuralRecon do).

The predicted mesh is rendered into the cameras of the frames used up to t (current
poses) with a CPU z-buffer (:mod:`livepose.core.evaluation.render`: the depth a ray cast
through each pixel centre returns, no OpenGL), and those depth maps are re-fused with the core TSDF at the evaluation voxel size; the marching-cubes
mesh of that volume is what gets scored. Surfaces that no camera looked at (a learned
method's hole filling behind walls, geometry outside every frustum) vanish, and the
predicted surface goes through the same fusion as the ground truth.

Speed: between checkpoints only the views whose render changed are re-fused
(:meth:`MeshTrimmer.update`, exact because the core TSDF sums integers); the views
are rendered at a reduced resolution
(``scale``, default 1/4): at 3 m a pixel of a 540 px wide image downscaled 4x covers
about 2.4 cm, still finer than the 4 cm voxels that are fused, so the trimmed mesh
barely changes (docs/evaluation.md has the measurement).
"""

from __future__ import annotations

import os
import time
from typing import Any, Iterator, NamedTuple, Optional, Sequence

import numpy as np
from numba import njit

from livepose.core.tsdf import TSDFVolume
from livepose.core.tsdf.mesh import splitmix64

__all__ = ["Camera", "FusedView", "scaled_camera", "camera_rays", "iter_depths", "render_depths", "triangle_keys", "changed_boxes", "view_sees_boxes", "pixels_seeing_boxes", "cull_views", "MeshTrimmer"]

#: (intrinsics (3, 3), camera-to-world pose (4, 4), (height, width)) of one view
Camera = tuple[np.ndarray, np.ndarray, tuple[int, int]]
#: (intrinsics (3, 3), camera-to-world pose (4, 4), rendered depth (H, W)) of a fused view
FusedView = tuple[np.ndarray, np.ndarray, np.ndarray]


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


_DIRS_CACHE: dict[tuple, np.ndarray] = {}


def _camera_dirs(K: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """(H*W, 3) camera-frame ray directions (z = 1) through the pixel centres; cached,
    since every view of a sequence shares them."""
    key = (int(hw[0]), int(hw[1]), np.asarray(K, dtype=np.float64).tobytes())
    dirs = _DIRS_CACHE.get(key)
    if dirs is None:
        h, w = hw
        v, u = np.mgrid[0:h, 0:w]
        x = (u.reshape(-1) - K[0, 2]) / K[0, 0]
        y = (v.reshape(-1) - K[1, 2]) / K[1, 1]
        dirs = np.stack([x, y, np.ones_like(x)], axis=1)
        if len(_DIRS_CACHE) > 16:
            _DIRS_CACHE.clear()
        _DIRS_CACHE[key] = dirs
    return dirs


def camera_rays(K: np.ndarray, pose: np.ndarray, hw: tuple[int, int], pixels: Optional[np.ndarray] = None) -> np.ndarray:
    """(H*W, 6) float32 rays (origin, direction) in world coordinates, one per pixel centre.

    Directions have camera-z component 1, so a hit distance is the pixel's z-depth.
    ``pose`` is camera-to-world (metres, OpenCV axes: x right, y down, z forward).
    ``pixels`` (flat indices): only those rays, (n, 6), the same values as the rows of
    the full set (tests/test_trim.py), without computing the others.
    """
    dirs_cam = _camera_dirs(K, hw)
    if pixels is not None:
        dirs_cam = dirs_cam[pixels]
    R, c = pose[:3, :3], pose[:3, 3]
    rays = np.empty((len(dirs_cam), 6), dtype=np.float32)
    rays[:, :3] = c
    rays[:, 3:] = dirs_cam @ R.T
    return rays


def iter_depths(
    mesh: Any, cameras: Sequence[Camera], pixels: Optional[Sequence[Optional[np.ndarray]]] = None, threads: int = 1,
) -> Iterator[np.ndarray]:
    """Yield, per camera, ``mesh`` (trimesh) rendered as (H, W) float32 z-depth, 0 = no hit.

    The z-buffer renderer of :mod:`livepose.core.evaluation.render`: each pixel gets the
    depth of the nearest triangle its centre ray meets (:func:`camera_rays`' rays).
    ``pixels[i]`` (flat pixel indices, or None for all) renders only those pixels of
    camera i and yields their depths, (n,) float32, the values a full render gives them.
    ``threads`` > 1 (0: all cores) renders that many views at a time (the renderer
    releases the GIL); the results do not depend on it.
    """
    from livepose.core.evaluation.render import MeshForRendering, render_depth

    if len(cameras) == 0:
        return
    pixels = [None] * len(cameras) if pixels is None else list(pixels)
    prepared = MeshForRendering(mesh.vertices, mesh.faces)
    jobs = [(K, P, hw, pix) for (K, P, hw), pix in zip(cameras, pixels)]
    n_threads = (os.cpu_count() or 1) if threads == 0 else int(threads)
    if n_threads <= 1 or len(jobs) < 2:
        for K, P, hw, pix in jobs:
            yield render_depth(prepared, K, P, hw, pix)
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=n_threads, thread_name_prefix="livepose-render") as pool:
        yield from pool.map(lambda job: render_depth(prepared, *job), jobs)


def render_depths(mesh: Any, cameras: Sequence[Camera]) -> list[np.ndarray]:
    """``mesh`` rendered into every camera: a list of (H, W) float32 z-depths, 0 = no hit."""
    return list(iter_depths(mesh, cameras))




def triangle_keys(mesh: Any) -> np.ndarray:
    """(F,) uint64 hash of each triangle's three float64 vertex positions (order-free).

    Two meshes share a triangle when it has the same corners, whatever the vertex and
    face order; used to find the part of a predicted mesh that changed. The float64 bits,
    since the renderer draws the float64 corners (float32 ones missed a corner that moved
    by less than float32 resolution, whose render still changed).
    """
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if len(faces) == 0:
        return np.zeros(0, dtype=np.uint64)
    bits = np.ascontiguousarray(mesh.vertices, dtype=np.float64).reshape(-1, 3).view(np.uint64)
    with np.errstate(over="ignore"):
        vh = splitmix64(splitmix64(splitmix64(bits[:, 0]) ^ bits[:, 1]) ^ bits[:, 2])
        a, b, c = vh[faces[:, 0]], vh[faces[:, 1]], vh[faces[:, 2]]
        lo = np.minimum(np.minimum(a, b), c)
        hi = np.maximum(np.maximum(a, b), c)
        mid = a + b + c - lo - hi  # exact in wrapping uint64 arithmetic: the sorted triple without a sort
        return splitmix64(splitmix64(splitmix64(lo) ^ mid) ^ hi)


@njit(cache=True, nogil=True)
def _not_in_other(ka, order_a, kb, order_b):
    """(len(ka),) and (len(kb),) bool: ka[i] not in kb, kb[j] not in ka; ``order_*`` sorts each
    (one merge of the two sorted lists)."""
    gone_a = np.zeros(ka.shape[0], dtype=np.bool_)
    gone_b = np.zeros(kb.shape[0], dtype=np.bool_)
    i = j = 0
    na, nb = ka.shape[0], kb.shape[0]
    while i < na and j < nb:
        x, y = ka[order_a[i]], kb[order_b[j]]
        if x < y:
            gone_a[order_a[i]] = True
            i += 1
        elif y < x:
            gone_b[order_b[j]] = True
            j += 1
        else:
            while i < na and ka[order_a[i]] == x:
                i += 1
            while j < nb and kb[order_b[j]] == x:
                j += 1
    for r in range(i, na):
        gone_a[order_a[r]] = True
    for r in range(j, nb):
        gone_b[order_b[r]] = True
    return gone_a, gone_b


def changed_boxes(old: Any, new: Any, cell_m: float = 0.5, old_keys: Optional[np.ndarray] = None, new_keys: Optional[np.ndarray] = None,
                  old_order: Optional[np.ndarray] = None, new_order: Optional[np.ndarray] = None) -> np.ndarray:
    """(N, 2, 3) min/max corners of boxes that hold every triangle in one mesh but not the other.

    Triangles are grouped by the ``cell_m`` cell of their first corner; each box bounds
    all three corners of its group's triangles, so a view whose frustum misses every
    box renders ``old`` and ``new`` identically. ``*_keys``: :func:`triangle_keys`
    of the meshes when already known, ``*_order``: their ``np.argsort`` (a trimmer
    keeps both from the last checkpoint, so each mesh's keys are sorted once).
    """
    ka = triangle_keys(old) if old_keys is None else np.asarray(old_keys, dtype=np.uint64)
    kb = triangle_keys(new) if new_keys is None else np.asarray(new_keys, dtype=np.uint64)
    f_old = np.ascontiguousarray(old.faces, dtype=np.int64).reshape(-1, 3)
    f_new = np.ascontiguousarray(new.faces, dtype=np.int64).reshape(-1, 3)
    v_old = np.ascontiguousarray(old.vertices, dtype=np.float64).reshape(-1, 3)
    v_new = np.ascontiguousarray(new.vertices, dtype=np.float64).reshape(-1, 3)
    # the compiled passes below index with these unchecked (numba does not bounds-check)
    for name, keys, faces in (("old_keys", ka, f_old), ("new_keys", kb, f_new)):
        if keys.shape != (len(faces),):
            raise ValueError(f"changed_boxes: {name} must hold one key per face of its mesh ({len(faces)}), "
                             f"got shape {keys.shape}: keys of another mesh?")
    oa = np.argsort(ka) if old_order is None else np.asarray(old_order, dtype=np.int64)
    ob = np.argsort(kb) if new_order is None else np.asarray(new_order, dtype=np.int64)
    for name, order, keys in (("old_order", oa, ka), ("new_order", ob, kb)):
        if order.shape != keys.shape or (len(order) and (order.min() < 0 or order.max() >= len(keys))):
            raise ValueError(f"changed_boxes: {name} must be the argsort of its {len(keys)} keys, got "
                             f"shape {order.shape}" + (f", values {order.min()}..{order.max()}" if len(order) else ""))
    gone_old, gone_new = _not_in_other(ka, oa, kb, ob)
    if not (gone_old.any() or gone_new.any()):
        return np.zeros((0, 2, 3))
    for which, v, f in (("old", v_old, f_old), ("new", v_new, f_new)):
        if len(f) and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"changed_boxes: the {which} mesh's faces refer to vertices {int(f.min())}..{int(f.max())}, "
                             f"but it has {len(v)} vertices")
    return _boxes_of_faces(v_old, f_old, gone_old, v_new, f_new, gone_new, float(cell_m))


@njit(cache=True, nogil=True)
def _boxes_of_faces(v_old, f_old, gone_old, v_new, f_new, gone_new, cell_m):
    """(N, 2, 3) min/max corners of the gone faces of both meshes, grouped by the ``cell_m``
    cell of each face's first corner (cells in x, y, z order)."""
    n = int(gone_old.sum() + gone_new.sum())
    corners = np.empty((n, 3, 3))
    t = 0
    for m in range(2):
        v, f, gone = (v_old, f_old, gone_old) if m == 0 else (v_new, f_new, gone_new)
        for i in range(f.shape[0]):
            if gone[i]:
                for j in range(3):
                    for a in range(3):
                        corners[t, j, a] = v[f[i, j], a]
                t += 1
    cells = np.empty((n, 3), dtype=np.int64)
    lo = np.full(3, np.iinfo(np.int64).max, dtype=np.int64)
    hi = np.full(3, np.iinfo(np.int64).min, dtype=np.int64)
    for i in range(n):
        for a in range(3):
            c = np.int64(np.floor(corners[i, 0, a] / cell_m))
            cells[i, a] = c
            lo[a] = min(lo[a], c)
            hi[a] = max(hi[a], c)
    group = np.empty(n, dtype=np.int64)
    for i in range(n):
        group[i] = ((cells[i, 0] - lo[0]) * (hi[1] - lo[1] + 1) + (cells[i, 1] - lo[1])) * (hi[2] - lo[2] + 1) + (cells[i, 2] - lo[2])
    order = np.argsort(group, kind="mergesort")
    n_boxes = 0
    for r in range(n):
        if r == 0 or group[order[r]] != group[order[r - 1]]:
            n_boxes += 1
    boxes = np.empty((n_boxes, 2, 3))
    b = -1
    for r in range(n):
        i = order[r]
        if r == 0 or group[i] != group[order[r - 1]]:
            b += 1
            for a in range(3):
                boxes[b, 0, a] = np.inf
                boxes[b, 1, a] = -np.inf
        for j in range(3):
            for a in range(3):
                x = corners[i, j, a]
                boxes[b, 0, a] = min(boxes[b, 0, a], x)
                boxes[b, 1, a] = max(boxes[b, 1, a], x)
    return boxes


@njit(cache=True, nogil=True)
def _cull_view(corners, w2c, K, h, w, max_depth, all_fraction):
    """One view against boxes ((N, 8, 3) corners, world): (kind, flat pixel indices).

    kind 0: no box can meet a ray of this view closer than ``max_depth`` (each lies wholly
    behind the camera, beyond max_depth, or past one plane of the pyramid through the
    outermost pixel centres, 1 pixel margin); 1: a seen box reaches behind the camera
    plane, or the pixels below cover more than ``all_fraction`` of the image (render it
    all); 2: the pixels whose ray may meet a box: the union of the rectangles spanned by
    each seen box's projected corners, widened by one pixel (every corner is in front).
    ``w2c`` (4, 4) world-to-camera.
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u0, u1 = (-1.0 - cx) / fx, (w - cx) / fx
    v0, v1 = (-1.0 - cy) / fy, (h - cy) / fy
    marks = np.zeros((h + 1, w + 1), dtype=np.int32)  # +1 / -1 at rectangle corners, then a 2D prefix sum
    xs = np.empty(8)
    ys = np.empty(8)
    zs = np.empty(8)
    seen_any = False
    for b in range(corners.shape[0]):
        behind = beyond = left = right = top = bottom = 0
        near = False
        for m in range(8):
            X, Y, Z = corners[b, m, 0], corners[b, m, 1], corners[b, m, 2]
            x = w2c[0, 0] * X + w2c[0, 1] * Y + w2c[0, 2] * Z + w2c[0, 3]
            y = w2c[1, 0] * X + w2c[1, 1] * Y + w2c[1, 2] * Z + w2c[1, 3]
            z = w2c[2, 0] * X + w2c[2, 1] * Y + w2c[2, 2] * Z + w2c[2, 3]
            xs[m], ys[m], zs[m] = x, y, z
            behind += z <= 0.0
            beyond += z > max_depth
            left += x < u0 * z
            right += x > u1 * z
            top += y < v0 * z
            bottom += y > v1 * z
            near |= z <= 1e-6
        if behind == 8 or beyond == 8 or left == 8 or right == 8 or top == 8 or bottom == 8:
            continue
        seen_any = True
        if near:
            return 1, np.zeros(0, dtype=np.int64)
        ulo = vlo = np.inf
        uhi = vhi = -np.inf
        for m in range(8):
            u = fx * xs[m] / zs[m] + cx
            v = fy * ys[m] / zs[m] + cy
            ulo, uhi, vlo, vhi = min(ulo, u), max(uhi, u), min(vlo, v), max(vhi, v)
        cu0 = int(min(max(np.floor(ulo) - 1.0, 0.0), w - 1.0))
        cu1 = int(min(max(np.ceil(uhi) + 1.0, 0.0), w - 1.0))
        cv0 = int(min(max(np.floor(vlo) - 1.0, 0.0), h - 1.0))
        cv1 = int(min(max(np.ceil(vhi) + 1.0, 0.0), h - 1.0))
        marks[cv0, cu0] += 1
        marks[cv0, cu1 + 1] -= 1
        marks[cv1 + 1, cu0] -= 1
        marks[cv1 + 1, cu1 + 1] += 1
    if not seen_any:
        return 0, np.zeros(0, dtype=np.int64)
    pix = np.empty(h * w, dtype=np.int64)
    n = 0
    for r in range(h):
        run = 0
        for c in range(w):
            if r > 0:
                marks[r, c] += marks[r - 1, c]  # column sums, row by row
            run += marks[r, c]
            if run > 0:
                pix[n] = r * w + c
                n += 1
    if n > all_fraction * h * w:
        return 1, np.zeros(0, dtype=np.int64)
    return 2, pix[:n].copy()


def _box_corners(boxes: np.ndarray) -> np.ndarray:
    """(N, 2, 3) min/max corners -> (N, 8, 3) float64 box corners."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 2, 3)
    lo, hi = b[:, 0], b[:, 1]
    return np.ascontiguousarray(np.stack([np.where(np.array(m, bool), hi, lo) for m in np.ndindex(2, 2, 2)], axis=1))


#: a view whose changed pixels cover more than this part of the image is rendered whole
_ALL_FRACTION = 0.7


def _cull(K: np.ndarray, pose: np.ndarray, hw: tuple[int, int], corners: np.ndarray, max_depth: float):
    from livepose.core.evaluation.render import world_to_camera

    w2c = world_to_camera(pose)
    return _cull_view(corners, w2c, np.ascontiguousarray(K, dtype=np.float64), int(hw[0]), int(hw[1]), float(max_depth),
                      _ALL_FRACTION)


def view_sees_boxes(K: np.ndarray, pose: np.ndarray, hw: tuple[int, int], boxes: np.ndarray, max_depth: float) -> bool:
    """False only when no box can meet a ray of this view closer than ``max_depth``.

    Conservative: a box is out when its 8 corners all lie beyond one plane of the
    pyramid through the outermost pixel centres (1 pixel margin), behind the camera, or
    deeper than ``max_depth`` (those depths are ignored by the fusion anyway).
    ``pose`` is camera-to-world (metres, OpenCV axes).
    """
    if len(boxes) == 0:
        return False
    return _cull(K, pose, hw, _box_corners(boxes), max_depth)[0] != 0


def pixels_seeing_boxes(K: np.ndarray, pose: np.ndarray, hw: tuple[int, int], boxes: np.ndarray, max_depth: float) -> Optional[np.ndarray]:
    """Flat indices of the pixels whose ray may meet one of ``boxes`` ((N, 2, 3) min/max), or None.

    Conservative: each box in front of the camera (every corner at z > 0) covers at most
    the rectangle spanned by its projected corners, widened by one pixel; a ray through
    any other pixel centre cannot meet it. None (render the whole view) when a box that
    may be seen reaches behind the camera plane, or the rectangles cover most of the image.
    ``pose`` is camera-to-world (metres, OpenCV axes).
    """
    if len(boxes) == 0:
        return np.zeros(0, dtype=np.int64)
    kind, pix = _cull(K, pose, hw, _box_corners(boxes), max_depth)
    return None if kind == 1 else pix


def cull_views(cameras: Sequence[Camera], boxes: np.ndarray, max_depth: float) -> list[Optional[np.ndarray]]:
    """:func:`view_sees_boxes` and :func:`pixels_seeing_boxes` for many views at once.

    Returns, per camera, what :func:`pixels_seeing_boxes` returns where
    :func:`view_sees_boxes` is True, and an empty array where it is False: the flat
    indices of the pixels to cast again, None (cast the whole view), or an empty array
    (nothing to cast). One compiled pass per view (at ``eval.stride=1`` a checkpoint
    tests hundreds of unchanged views; numpy's pipeline cost more than the renders it
    saved), the same function as the one-view calls, so the same answers.
    """
    if len(boxes) == 0:
        return [np.zeros(0, dtype=np.int64) for _ in cameras]
    corners = _box_corners(boxes)
    out: list[Optional[np.ndarray]] = []
    for K, P, hw in cameras:
        kind, pix = _cull(K, P, hw, corners, max_depth)
        out.append(None if kind == 1 else pix)
    return out


def _same(a: np.ndarray, b: Any) -> bool:
    """Whether two float64 arrays hold the same values, bit for bit (a pose, intrinsics, a
    depth map): ``np.array_equal`` costs more than the comparison on these small arrays."""
    b = np.asarray(b, dtype=np.float64) if not isinstance(b, np.ndarray) or b.dtype != a.dtype else b
    return a.shape == b.shape and a.tobytes() == b.tobytes()


class _MeshCopy(NamedTuple):
    """The (V, 3) vertices and (F, 3) faces of the last mesh a trimmer saw (what changed_boxes reads)."""

    vertices: np.ndarray
    faces: np.ndarray


class MeshTrimmer:
    """Render-and-refuse trimming with the evaluation's TSDF parameters.

    Args:
        voxel_size, trunc_voxels, max_depth: as the live ground truth (so the predicted
            surface is fused exactly like the GT depth).
        scale: render resolution relative to each frame (1 = full size).
        threads: views rendered at a time (0 = all cores; the evaluator passes
            ``eval.workers``, 1 by default, like its TSDF updates and KD-tree queries).
    """

    def __init__(self, voxel_size: float = 0.04, trunc_voxels: float = 3.0, max_depth: float = 3.0, scale: float = 0.25,
                 threads: int = 0) -> None:
        if not 0 < scale <= 1:
            raise ValueError(f"trim scale: expected 0 < scale <= 1, got {scale}")
        self.voxel_size, self.trunc_voxels, self.max_depth = float(voxel_size), float(trunc_voxels), float(max_depth)
        self.scale = float(scale)
        if int(threads) != threads or threads < 0:
            raise ValueError(f"trim threads: expected 0 (all cores) or a positive integer, got {threads!r}")
        self.threads = int(threads)
        self.last_timing: dict[str, float] = {}
        self._volume: Optional[TSDFVolume] = None
        #: view key -> (K, pose, rendered depth) currently fused in the incremental volume
        self._fused: dict[int, FusedView] = {}
        #: view key -> the blocks its fused depth wrote to (TSDFVolume.integrate's return value)
        self._blocks: dict[int, np.ndarray] = {}
        self._mesh = None
        self._last_input: Optional[_MeshCopy] = None  # a copy of the mesh of the last update (to find what changed)
        self._last_keys: Optional[np.ndarray] = None  # its triangle_keys
        self._last_order: Optional[np.ndarray] = None  # and their argsort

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
        depths = iter_depths(mesh, cameras, threads=self.threads)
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

        A view (key: frame index; camera already scaled) is rendered again only when it
        is new, moved, or its frustum meets a triangle that appeared or disappeared since
        the last call (:func:`changed_boxes`, :func:`view_sees_boxes`); it is re-fused
        only when its render differs from what is fused (de-integrating the old depth
        with the old pose); views that left ``views`` are de-integrated. The core TSDF sums integers, so the
        volume equals :meth:`trim`'s from-scratch fusion exactly (tests/test_trim.py);
        for the same reason nothing of it needs saving for a resume (:meth:`reset`).
        """
        t0 = time.perf_counter()
        if self._volume is None:
            self._volume = self._new_volume()
        keys_now = triangle_keys(mesh)
        order_now = np.argsort(keys_now)
        keys, pixels = self._plan_renders(mesh, views, keys_now, order_now)
        c0 = time.perf_counter()
        render_s, fuse_s, n_refused = self._render_and_refuse(mesh, views, keys, pixels)
        # a copy: a method may hand in the same mesh object, changed in place, at the next call
        self._last_input = _MeshCopy(np.array(mesh.vertices, dtype=np.float64), np.array(mesh.faces, dtype=np.int64))
        self._last_keys, self._last_order = keys_now, order_now
        f0 = time.perf_counter()
        n_refused += self._drop_views_not_in(views)
        fuse_s += time.perf_counter() - f0
        m0 = time.perf_counter()
        if n_refused or self._mesh is None:
            self._mesh = self._volume.extract_mesh()
        self.last_timing = {
            "cull_ms": 1000 * (c0 - t0),
            "render_ms": 1000 * render_s,
            "fuse_ms": 1000 * fuse_s,
            "mesh_ms": 1000 * (time.perf_counter() - m0),
            "total_ms": 1000 * (time.perf_counter() - t0),
            "n_rendered": len(keys),
            "n_refused": n_refused,
        }
        return self._mesh

    def _plan_renders(self, mesh: Any, views: dict[int, Camera], keys_now: np.ndarray, order_now: np.ndarray
                      ) -> tuple[list[int], list[Optional[np.ndarray]]]:
        """The views to render again, in frame order, each with the pixels to cast (None: all of them).

        New and moved views are rendered whole; a view whose camera is unchanged casts only
        the rays that may meet a triangle that appeared or disappeared since the last call
        (:func:`cull_views`), and none at all when no such ray exists.
        """
        fused = self._fused
        boxes = None
        if self._last_input is not None:
            boxes = changed_boxes(self._last_input, mesh, old_keys=self._last_keys, new_keys=keys_now,
                                  old_order=self._last_order, new_order=order_now)
        keys, pixels, same = [], [], []
        for k in sorted(views):
            K, P, hw = views[k]
            old = fused.get(k)
            if old is None or boxes is None or not (_same(old[1], P) and _same(old[0], K) and old[2].shape == tuple(hw)):
                keys.append(k)
                pixels.append(None)
            else:
                same.append(k)
        if same:
            for k, pix in zip(same, cull_views([views[k] for k in same], boxes, self.max_depth)):
                if pix is None or len(pix):
                    keys.append(k)
                    pixels.append(pix)
        order = sorted(range(len(keys)), key=keys.__getitem__)  # frame order, as before
        return [keys[i] for i in order], [pixels[i] for i in order]

    def _render_and_refuse(self, mesh: Any, views: dict[int, Camera], keys: list[int],
                           pixels: list[Optional[np.ndarray]]) -> tuple[float, float, int]:
        """Render the planned views and re-fuse those whose depth changed; (render s, fuse s, views re-fused).

        A changed view is de-integrated with its old depth and pose and integrated with the
        new (``replace_depth`` when only the depth changed: the same sums, fewer blocks re-meshed).
        """
        vol, fused = self._volume, self._fused
        cams = [views[k] for k in keys]
        render_s = fuse_s = 0.0
        n_refused = 0
        depths = iter_depths(mesh, cams, pixels, self.threads)
        for key, (K, P, _), pix in zip(keys, cams, pixels):
            r0 = time.perf_counter()
            depth = next(depths)
            if pix is not None:  # the other rays miss every changed triangle: their depth is the fused one
                part, depth = depth, fused[key][2].copy()
                depth.reshape(-1)[pix] = part
            r1 = time.perf_counter()
            render_s += r1 - r0
            old = fused.get(key)
            same_camera = old is not None and _same(old[1], P) and _same(old[0], K)
            if same_camera and _same(old[2], depth):
                continue
            blocks = self._blocks.pop(key, None)
            if same_camera and old[2].any() and depth.any():
                # the same as below; re-meshes only what changed
                self._blocks[key] = vol.replace_depth(old[2], depth, K, P, old_blocks=blocks)
            elif old is not None and old[2].any() and depth.any():  # a moved camera: one pass
                self._blocks[key] = vol.move_frame(old[2], old[0], old[1], depth, K, P, old_blocks=blocks)
            else:
                if old is not None and old[2].any():
                    vol.deintegrate(old[2], old[0], old[1], blocks=blocks)
                if depth.any():
                    self._blocks[key] = vol.integrate(depth, K, P)
            fused[key] = (np.array(K, dtype=np.float64), np.array(P, dtype=np.float64), depth)
            n_refused += 1
            fuse_s += time.perf_counter() - r1
        return render_s, fuse_s, n_refused

    def _drop_views_not_in(self, views: dict[int, Camera]) -> int:
        """De-integrate every fused view that left ``views``; returns how many."""
        gone = [k for k in self._fused if k not in views]
        for key in gone:
            K, P, depth = self._fused.pop(key)
            blocks = self._blocks.pop(key, None)
            if depth.any():
                self._volume.deintegrate(depth, K, P, blocks=blocks)
        return len(gone)

    def reset(self) -> None:
        """Forget the incremental volume; the next :meth:`update` fuses every view."""
        self._volume, self._fused, self._blocks, self._mesh, self._last_input = None, {}, {}, None, None
