"""Depth rendering of a triangle mesh into pinhole cameras (the trim's renderer), on the CPU.

Why a z-buffer and not ray casting: the trim renders the predicted mesh into hundreds of
small views per checkpoint (135x90 for the 540x360 sample). Casting one ray per pixel
through a BVH (Open3D's Embree scene, used before 2026-12-23) cost about 2.7 ms of CPU
per view plus a BVH build per checkpoint; projecting the mesh once per view and filling
the pixels each triangle covers costs about 0.9 ms on the same 65 k-triangle mesh, with
the same hits: a pixel gets the z-depth of the nearest triangle its centre ray meets,
exactly what a ray cast returns (Embree's float32 result differs by up to 3e-5 relative).

Conventions: the ray of pixel (u, v) (0-based, centre at the integer coordinate) has the
camera-frame direction ((u - cx) / fx, (v - cy) / fy, 1), so a hit's ray parameter is its
z-depth. A ray is inside a triangle when it is on the same side of the three planes
through the camera centre and each edge (non-strict, so an edge shared by two triangles
is never a crack); its depth is where it meets the triangle's plane. Triangles wholly
behind the camera are skipped; those that cross the camera plane are clipped at 0.1 mm
for their pixel box (a surface closer to the camera centre than that is not drawn).
"""

from __future__ import annotations

from typing import Optional

import numpy as np
from numba import njit

__all__ = ["MeshForRendering", "render_depth", "world_to_camera"]

#: a triangle's part in front of z = _CLIP_Z (metres) decides the pixels it may cover
_CLIP_Z = 1e-4


@njit(cache=True, nogil=True, inline="always")
def _to_camera(R, p):
    return (R[0, 0] * p[0] + R[0, 1] * p[1] + R[0, 2] * p[2] + R[0, 3],
            R[1, 0] * p[0] + R[1, 1] * p[1] + R[1, 2] * p[2] + R[1, 3],
            R[2, 0] * p[0] + R[2, 1] * p[1] + R[2, 2] * p[2] + R[2, 3])


@njit(cache=True, nogil=True, inline="always")
def _none_wanted(wanted, u_lo, u_hi, v_lo, v_hi, r0, r1, c0, c1):
    """Whether no asked-for pixel centre lies in [u_lo, u_hi] x [v_lo, v_hi] (1 pixel wider)."""
    x0 = max(c0, int(np.floor(max(u_lo, c0 - 1.0))) - 1)
    x1 = min(c1 - 1, int(np.ceil(min(u_hi, c1 + 1.0))) + 1)
    y0 = max(r0, int(np.floor(max(v_lo, r0 - 1.0))) - 1)
    y1 = min(r1 - 1, int(np.ceil(min(v_hi, r1 + 1.0))) + 1)
    if x0 > x1 or y0 > y1:
        return True
    return wanted[y1 + 1, x1 + 1] - wanted[y0, x1 + 1] - wanted[y1 + 1, x0] + wanted[y0, x0] == 0


@njit(cache=True, nogil=True)
def _render(verts, faces, cell_start, cell_vstart, cell_lo, cell_hi, max_cell_verts, world_to_cam, K, height, width, box,
            wanted, out):
    """Fill ``out`` (height, width) float32 with the nearest z-depth (0: no surface) in rows box[0] .. box[1] - 1
    and columns box[2] .. box[3] - 1 (the rest stays 0).

    ``faces`` (F, 3) index ``verts`` (Vc, 3), grouped by cell: faces cell_start[k] ..
    cell_start[k + 1] - 1 of cell k use its own copies of their corners, verts
    cell_vstart[k] .. cell_vstart[k + 1] - 1, which lie in the box cell_lo[k] .. cell_hi[k].
    A cell wholly behind the camera or whose projection misses the pixel box is skipped;
    the corners of a cell that is not are moved into the camera frame and projected once
    (``max_cell_verts``: the most a cell has), not once per face that uses them: the same
    arithmetic, so the same depths.
    ``wanted`` (height + 1, width + 1) int32: the summed-area table of the pixels asked
    for (all ones for a full render); a cell or face whose pixel box holds none is skipped.
    """
    R = world_to_cam
    fx = K[0, 0]
    fy = K[1, 1]
    cx = K[0, 2]
    cy = K[1, 2]
    r0, r1, c0, c1 = box[0], box[1], box[2], box[3]
    zbuf = np.full((height, width), np.inf)
    corner = np.empty(3)
    dxs = np.empty(width)  # each column's and row's ray direction, as (u - cx) / fx and (v - cy) / fy
    for px in range(width):
        dxs[px] = (px - cx) / fx
    dys = np.empty(height)
    for py in range(height):
        dys[py] = (py - cy) / fy
    cam = np.empty((max(max_cell_verts, 1), 5))  # a cell's corners: camera x, y, z and pixel u, v (z > 0)
    for k in range(cell_start.shape[0] - 1):
        # the cell's box: skipped when all 8 corners are behind the camera, or all project past one side of
        # the pixel box, or (all in front) the pixels they span hold none asked for
        behind = 0
        left = right = top = bottom = 0
        u_lo = np.inf
        u_hi = -np.inf
        v_lo = np.inf
        v_hi = -np.inf
        for m in range(8):
            corner[0] = cell_hi[k, 0] if m & 1 else cell_lo[k, 0]
            corner[1] = cell_hi[k, 1] if m & 2 else cell_lo[k, 1]
            corner[2] = cell_hi[k, 2] if m & 4 else cell_lo[k, 2]
            X, Y, Z = _to_camera(R, corner)
            if Z <= 0.0:
                behind += 1
                continue
            u = fx * X / Z + cx
            v = fy * Y / Z + cy
            left += u < c0 - 0.5
            right += u > c1 - 0.5
            top += v < r0 - 0.5
            bottom += v > r1 - 0.5
            u_lo, u_hi, v_lo, v_hi = min(u_lo, u), max(u_hi, u), min(v_lo, v), max(v_hi, v)
        if behind == 8 or (behind == 0 and (left == 8 or right == 8 or top == 8 or bottom == 8)):
            continue
        if behind == 0 and _none_wanted(wanted, u_lo, u_hi, v_lo, v_hi, r0, r1, c0, c1):
            continue
        vs = cell_vstart[k]
        for i in range(vs, cell_vstart[k + 1]):
            X, Y, Z = _to_camera(R, verts[i])
            j = i - vs
            cam[j, 0] = X
            cam[j, 1] = Y
            cam[j, 2] = Z
            if Z > 0.0:
                cam[j, 3] = fx * X / Z + cx
                cam[j, 4] = fy * Y / Z + cy
        for f in range(cell_start[k], cell_start[k + 1]):
            a, b, c = faces[f, 0] - vs, faces[f, 1] - vs, faces[f, 2] - vs
            Az, Bz, Cz = cam[a, 2], cam[b, 2], cam[c, 2]
            if Az <= 0.0 and Bz <= 0.0 and Cz <= 0.0:
                continue
            Ax, Ay = cam[a, 0], cam[a, 1]
            Bx, By = cam[b, 0], cam[b, 1]
            Cx, Cy = cam[c, 0], cam[c, 1]
            if Az > 0.0 and Bz > 0.0 and Cz > 0.0:
                ua, va = cam[a, 3], cam[a, 4]
                ub, vb = cam[b, 3], cam[b, 4]
                uc, vc = cam[c, 3], cam[c, 4]
                u_lo, u_hi = min(ua, ub, uc), max(ua, ub, uc)
                v_lo, v_hi = min(va, vb, vc), max(va, vb, vc)
            else:  # crosses the camera plane: the box of its part in front of _CLIP_Z
                u_lo = np.inf
                u_hi = -np.inf
                v_lo = np.inf
                v_hi = -np.inf
                for e in range(3):
                    if e == 0:
                        px_, py_, pz_, qx_, qy_, qz_ = Ax, Ay, Az, Bx, By, Bz
                    elif e == 1:
                        px_, py_, pz_, qx_, qy_, qz_ = Bx, By, Bz, Cx, Cy, Cz
                    else:
                        px_, py_, pz_, qx_, qy_, qz_ = Cx, Cy, Cz, Ax, Ay, Az
                    if pz_ >= _CLIP_Z:
                        uu = fx * px_ / pz_ + cx
                        vv = fy * py_ / pz_ + cy
                        u_lo, u_hi, v_lo, v_hi = min(u_lo, uu), max(u_hi, uu), min(v_lo, vv), max(v_hi, vv)
                    if (pz_ - _CLIP_Z) * (qz_ - _CLIP_Z) < 0.0:
                        t = (_CLIP_Z - pz_) / (qz_ - pz_)
                        uu = fx * (px_ + t * (qx_ - px_)) / _CLIP_Z + cx
                        vv = fy * (py_ + t * (qy_ - py_)) / _CLIP_Z + cy
                        u_lo, u_hi, v_lo, v_hi = min(u_lo, uu), max(u_hi, uu), min(v_lo, vv), max(v_hi, vv)
            if not (u_hi >= c0 - 0.5 and u_lo <= c1 - 0.5 and v_hi >= r0 - 0.5 and v_lo <= r1 - 0.5):
                continue
            # pixel centres in the box, widened by a hair so that rounding never drops a covered one
            x0 = max(c0, int(np.ceil(max(u_lo, c0 - 1.0) - 1e-6)))
            x1 = min(c1 - 1, int(np.floor(min(u_hi, c1 + 1.0) + 1e-6)))
            y0 = max(r0, int(np.ceil(max(v_lo, r0 - 1.0) - 1e-6)))
            y1 = min(r1 - 1, int(np.floor(min(v_hi, r1 + 1.0) + 1e-6)))
            if x0 > x1 or y0 > y1:
                continue
            if wanted[y1 + 1, x1 + 1] - wanted[y0, x1 + 1] - wanted[y1 + 1, x0] + wanted[y0, x0] == 0:
                continue
            e1x, e1y, e1z = Bx - Ax, By - Ay, Bz - Az
            e2x, e2y, e2z = Cx - Ax, Cy - Ay, Cz - Az
            nx = e1y * e2z - e1z * e2y
            ny = e1z * e2x - e1x * e2z
            nz = e1x * e2y - e1y * e2x
            nA = nx * Ax + ny * Ay + nz * Az
            # planes through the camera centre and each edge: A x B, B x C, C x A
            abx, aby, abz = Ay * Bz - Az * By, Az * Bx - Ax * Bz, Ax * By - Ay * Bx
            bcx, bcy, bcz = By * Cz - Bz * Cy, Bz * Cx - Bx * Cz, Bx * Cy - By * Cx
            cax, cay, caz = Cy * Az - Cz * Ay, Cz * Ax - Cx * Az, Cx * Ay - Cy * Ax
            # branch-free per pixel (about a third faster: whether a pixel is inside is a coin toss for
            # the branch predictor); den = 0: the ray lies in the triangle's plane, or it is degenerate
            for py in range(y0, y1 + 1):
                dy = dys[py]
                for px in range(x0, x1 + 1):
                    dx = dxs[px]
                    s1 = abx * dx + aby * dy + abz
                    s2 = bcx * dx + bcy * dy + bcz
                    s3 = cax * dx + cay * dy + caz
                    den = nx * dx + ny * dy + nz
                    z = nA / den if den != 0.0 else -1.0
                    zb = zbuf[py, px]
                    inside = ((s1 >= 0.0) & (s2 >= 0.0) & (s3 >= 0.0)) | ((s1 <= 0.0) & (s2 <= 0.0) & (s3 <= 0.0))
                    zbuf[py, px] = z if inside & (z > 0.0) & (z < zb) else zb
    for py in range(r0, r1):
        for px in range(c0, c1):
            z = zbuf[py, px]
            out[py, px] = np.float32(z) if z < np.inf else np.float32(0.0)


class MeshForRendering:
    """A mesh prepared once for many :func:`render_depth` calls: face corners grouped by ``cell_m`` cells.

    Why: a partial re-render (a few hundred pixels of a view) would otherwise visit every
    triangle; with the faces grouped by cell (of their first corner) and each cell's box,
    the cells a view cannot see are skipped whole (on a 65 k-triangle hololens mesh: 0.9 ms
    a 135x90 view, 0.2 ms for a strip of 80 pixels).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, cell_m: float = 0.35) -> None:
        v = np.ascontiguousarray(vertices, dtype=np.float64).reshape(-1, 3)
        f = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
        if len(f) and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"mesh to render: faces refer to vertices {int(f.min())}..{int(f.max())}, "
                             f"but there are {len(v)} vertices")
        if len(f) and not np.isfinite(v).all() and not np.isfinite(v[np.unique(f)]).all():  # the cheap test first
            used = np.unique(f)
            bad = used[~np.isfinite(v[used]).all(axis=1)]
            raise ValueError(f"mesh to render: {len(bad)} of its {len(v)} vertices used by faces are not finite "
                             f"(first: vertex {int(bad[0])}); a method's mesh must have finite vertices")
        self.n_faces = len(f)
        if len(f) == 0:
            self.verts = np.zeros((0, 3))
            self.faces = np.zeros((0, 3), dtype=np.int64)
            self.cell_start = self.cell_vstart = np.zeros(1, dtype=np.int64)
            self.cell_lo = self.cell_hi = np.zeros((0, 3))
            self.max_cell_verts = 0
            return
        key = _face_cell_keys(v, f, float(cell_m))
        order = np.argsort(key, kind="stable")
        key = key[order]
        starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
        self.cell_start = np.r_[starts, len(key)].astype(np.int64)
        self.verts, self.faces, self.cell_vstart, self.cell_lo, self.cell_hi = _group(v, f, order, self.cell_start)
        self.max_cell_verts = int(np.diff(self.cell_vstart).max())


@njit(cache=True, nogil=True)
def _face_cell_keys(v, f, cell_m):
    """(F,) int64: the ``cell_m`` cell of each face's first corner, numbered x, then y, then z
    from the mesh's lowest cell (one pass; numpy's (F, 3) column reductions cost 8 ms a mesh)."""
    n = f.shape[0]
    cells = np.empty((n, 3), dtype=np.int64)
    lo = np.full(3, np.iinfo(np.int64).max, dtype=np.int64)
    hi = np.full(3, np.iinfo(np.int64).min, dtype=np.int64)
    for i in range(n):
        for a in range(3):
            c = np.int64(np.floor(v[f[i, 0], a] / cell_m))
            cells[i, a] = c
            lo[a] = min(lo[a], c)
            hi[a] = max(hi[a], c)
    d1 = hi[1] - lo[1] + 1
    d2 = hi[2] - lo[2] + 1
    key = np.empty(n, dtype=np.int64)
    for i in range(n):
        key[i] = ((cells[i, 0] - lo[0]) * d1 + (cells[i, 1] - lo[1])) * d2 + (cells[i, 2] - lo[2])
    return key


@njit(cache=True, nogil=True)
def _group(v, f, order, cell_start):
    """The faces in ``order`` with each cell's own copy of the vertices its faces use.

    Returns (Vc, 3) vertices (cell by cell, in first-use order), (F, 3) faces indexing
    them, (C + 1,) the first vertex of each cell, and each cell's (C, 3) min / max corner.
    """
    n_cells = cell_start.shape[0] - 1
    n_faces = order.shape[0]
    verts = np.empty((3 * n_faces, 3))
    faces = np.empty((n_faces, 3), dtype=np.int64)
    cell_vstart = np.zeros(n_cells + 1, dtype=np.int64)
    seen_in = np.full(v.shape[0], -1, dtype=np.int64)  # the cell that last copied each vertex
    copy_of = np.empty(v.shape[0], dtype=np.int64)
    lo = np.full((n_cells, 3), np.inf)
    hi = np.full((n_cells, 3), -np.inf)
    n = 0
    for k in range(n_cells):
        cell_vstart[k] = n
        for i in range(cell_start[k], cell_start[k + 1]):
            face = order[i]
            for j in range(3):
                g = f[face, j]
                if seen_in[g] != k:
                    seen_in[g] = k
                    copy_of[g] = n
                    for a in range(3):
                        x = v[g, a]
                        verts[n, a] = x
                        lo[k, a] = min(lo[k, a], x)
                        hi[k, a] = max(hi[k, a], x)
                    n += 1
                faces[i, j] = copy_of[g]
    cell_vstart[n_cells] = n
    return verts[:n].copy(), faces, cell_vstart, lo, hi


def render_depth(mesh: MeshForRendering, K: np.ndarray, pose: np.ndarray, hw: tuple[int, int],
                 pixels: Optional[np.ndarray] = None) -> np.ndarray:
    """The mesh seen by one camera.

    Args:
        mesh: the triangles (:class:`MeshForRendering`, world metres).
        K: (3, 3) intrinsics; pose: (4, 4) camera-to-world (metres, OpenCV axes); hw: (H, W).
        pixels: flat pixel indices to render (None: all): only their rows and columns'
            box is filled, and their values are those of a full render.
    Returns:
        (H, W) float32 z-depth (0 = no surface), or (n,) for ``pixels``.
    """
    h, w = int(hw[0]), int(hw[1])
    out = np.zeros((h, w), dtype=np.float32)
    if pixels is not None and len(pixels) == 0:
        return np.zeros(0, dtype=np.float32)
    if pixels is None:
        box, wanted = np.array([0, h, 0, w], dtype=np.int64), _all_pixels_table(h, w)
    else:
        pixels = np.asarray(pixels, dtype=np.int64)
        box, wanted = _pixels_table(pixels.reshape(-1), h, w)
        if pixels.ndim != 1 or box[0] < 0:
            raise ValueError(f"render_depth: pixels must be flat indices 0..{h * w - 1} of the {h}x{w} image")
    if mesh.n_faces:
        _render(mesh.verts, mesh.faces, mesh.cell_start, mesh.cell_vstart, mesh.cell_lo, mesh.cell_hi, mesh.max_cell_verts,
                world_to_camera(pose), np.ascontiguousarray(K, dtype=np.float64), h, w, box, wanted, out)
    return out if pixels is None else out.reshape(-1)[pixels]


_WORLD_TO_CAMERA: dict[bytes, np.ndarray] = {}


def world_to_camera(pose: np.ndarray) -> np.ndarray:
    """``np.linalg.inv(pose)`` (4, 4), remembered for the last few thousand poses (read only).

    Why: the trim culls and renders the same unmoved views at every checkpoint, and a
    4 x 4 inverse through LAPACK costs more than the rest of a culling test.
    """
    p = np.ascontiguousarray(pose, dtype=np.float64)
    key = p.tobytes()
    inv = _WORLD_TO_CAMERA.get(key)
    if inv is None:
        inv = np.ascontiguousarray(np.linalg.inv(p))
        inv.setflags(write=False)
        if len(_WORLD_TO_CAMERA) >= 8192:
            _WORLD_TO_CAMERA.clear()
        _WORLD_TO_CAMERA[key] = inv
    return inv


_ALL_PIXELS: dict[tuple[int, int], np.ndarray] = {}


def _all_pixels_table(h: int, w: int) -> np.ndarray:
    """The (h + 1, w + 1) summed-area table of a full render (read only; one per image size)."""
    table = _ALL_PIXELS.get((h, w))
    if table is None:
        table = np.zeros((h + 1, w + 1), dtype=np.int32)
        table[1:, 1:] = np.arange(1, h + 1, dtype=np.int32)[:, None] * np.arange(1, w + 1, dtype=np.int32)[None, :]
        table.setflags(write=False)
        if len(_ALL_PIXELS) > 16:
            _ALL_PIXELS.clear()
        _ALL_PIXELS[(h, w)] = table
    return table


@njit(cache=True, nogil=True)
def _pixels_table(pixels, h, w):
    """(rows r0, r1 and columns c0, c1 that hold the flat ``pixels``, (h + 1, w + 1) int32
    summed-area table of them) for :func:`_render`; box[0] = -1 when a pixel is outside the image."""
    mask = np.zeros((h, w), dtype=np.int32)
    r0, r1, c0, c1 = h, 0, w, 0
    for i in range(pixels.shape[0]):
        if pixels[i] < 0 or pixels[i] >= h * w:  # refused by the caller (box[0] = -1)
            box = np.full(4, -1, dtype=np.int64)
            return box, mask[:0, :0].copy()
        r = pixels[i] // w
        c = pixels[i] - r * w
        mask[r, c] = 1
        r0, r1, c0, c1 = min(r0, r), max(r1, r + 1), min(c0, c), max(c1, c + 1)
    table = np.zeros((h + 1, w + 1), dtype=np.int32)
    for r in range(h):
        row = 0
        for c in range(w):
            row += mask[r, c]
            table[r + 1, c + 1] = table[r, c + 1] + row
    box = np.empty(4, dtype=np.int64)
    box[0], box[1], box[2], box[3] = r0, r1, c0, c1
    return box, table
