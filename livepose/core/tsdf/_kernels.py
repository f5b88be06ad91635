"""numba kernels of the TSDF engine (compiled once, cached on disk with ``cache=True``).

Why integers: a voxel stores the *sums* ``sum(w_q * d_q)`` (int64) and ``sum(w_q)``
(int32) of quantised weights ``w_q`` and quantised distances ``d_q``. Integer addition
is associative, so de-integrating a frame (adding the same terms with the opposite
sign) leaves exactly the state that fusing the remaining frames alone gives, in any
order. The running average tsdf' = (tsdf*W + w*d) / (W + w) is the read-out
``sum / W``.

Why plain threads over blocks: the kernels are compiled with ``nogil=True``; the
caller (:mod:`livepose.core.tsdf.volume`) cuts a frame's blocks into small chunks that
the calling thread and a few pool threads claim one at a time. A block's voxels are updated by one thread only, so
the updates need no atomics, and the same arithmetic runs for both signs. numba's own
``parallel=True`` (OpenMP) pool was measured 5x slower than one thread on a loaded
2-core machine, because its workers spin at every per-frame barrier; with claimed
chunks the calling thread never waits for a worker that the OS has not scheduled yet
(it just does the work itself), and the kernels are safe to call from several Python
threads at once.
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: one unit of distance in the stored sums is 1/DIST_SCALE of the truncation distance
DIST_SCALE = 1 << 15
#: one unit of weight in the stored sums is 1/WEIGHT_SCALE
WEIGHT_SCALE = 1 << 8
#: block coordinates are packed into one int64 key, 21 bits per axis, offset by KEY_OFFSET
KEY_BITS = 21
KEY_OFFSET = 1 << 20
KEY_MASK = (1 << KEY_BITS) - 1


def pack_keys(coords: np.ndarray) -> np.ndarray:
    """(N, 3) int block coordinates -> (N,) int64 keys (sortable: x, then y, then z)."""
    c = np.asarray(coords, dtype=np.int64) + KEY_OFFSET
    return (c[:, 0] << (2 * KEY_BITS)) | (c[:, 1] << KEY_BITS) | c[:, 2]


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    """(N,) int64 keys -> (N, 3) int64 block coordinates."""
    k = np.asarray(keys, dtype=np.int64)
    out = np.empty((k.shape[0], 3), dtype=np.int64)
    out[:, 0] = ((k >> (2 * KEY_BITS)) & KEY_MASK) - KEY_OFFSET
    out[:, 1] = ((k >> KEY_BITS) & KEY_MASK) - KEY_OFFSET
    out[:, 2] = (k & KEY_MASK) - KEY_OFFSET
    return out


@njit(cache=True, nogil=True)
def touched_block_keys(depth, K, cam_to_world, voxel_size, block_size, trunc, max_depth, stride, n_samples):
    """Keys of the blocks that the truncation band of one depth map passes through.

    depth (H, W) float32 metres; K (3, 3); cam_to_world (4, 4) camera-to-world (metres,
    OpenCV axes). Every ``stride``-th pixel is sampled at ``n_samples`` depths evenly
    spread over [d - trunc, d + trunc]. Returns (M,) int64, -1 where nothing was hit
    (duplicates kept; the caller sorts and deduplicates).

    The set depends on this frame alone, which is what makes de-integration exact: a
    frame writes only into the blocks it touches itself.
    """
    H, W = depth.shape
    rows = (H + stride - 1) // stride
    cols = (W + stride - 1) // stride
    out = np.full(rows * cols * n_samples, -1, dtype=np.int64)
    fx = K[0, 0]
    fy = K[1, 1]
    cx = K[0, 2]
    cy = K[1, 2]
    inv_vs = 1.0 / voxel_size
    step = 2.0 * trunc / (n_samples - 1) if n_samples > 1 else 0.0
    for r in range(rows):
        v = r * stride
        for c in range(cols):
            u = c * stride
            d = depth[v, u]
            if not (d > 0.0) or d > max_depth:
                continue
            rx = (u - cx) / fx
            ry = (v - cy) / fy
            base = (r * cols + c) * n_samples
            for s in range(n_samples):
                z = d - trunc + step * s
                if z <= 0.0:
                    continue
                xc = rx * z
                yc = ry * z
                key = 0
                for a in range(3):
                    w = cam_to_world[a, 0] * xc + cam_to_world[a, 1] * yc + cam_to_world[a, 2] * z + cam_to_world[a, 3]
                    ijk = np.int64(np.floor(w * inv_vs + 0.5))
                    b = ijk // block_size  # floor division, also for negatives
                    key = (key << KEY_BITS) | (b + KEY_OFFSET)
                out[base + s] = key
    return out


@njit(cache=True, nogil=True)
def update_blocks(
    stats,
    start,
    stop,
    slots,
    block_coords,
    tsdf_sum,
    weight_sum,
    color_sum,
    depth,
    color,
    use_color,
    K,
    world_to_cam,
    voxel_size,
    block_size,
    trunc,
    max_depth,
    weight_q,
):
    """Add (``weight_q`` > 0) or remove (< 0) one frame in the blocks ``slots``.

    For each voxel centre ``ijk * voxel_size``: project with rounding to the nearest
    pixel, keep it when in the image, z > 0, 0 < d <= max_depth and d - z >= -trunc, and
    add ``weight_q * round(min(1, (d - z) / trunc) * DIST_SCALE)`` to its tsdf sum and
    ``weight_q`` to its weight sum (colour: ``weight_q * rgb``).

    Processes ``slots[start:stop]`` (one chunk of the frame's blocks) and writes per slot into
    ``stats`` (n, 3): voxels updated, voxels whose weight went negative, voxels with a
    positive weight afterwards.
    """
    H, W = depth.shape
    n = slots.shape[0]
    fx = K[0, 0]
    fy = K[1, 1]
    cx = K[0, 2]
    cy = K[1, 2]
    inv_trunc = 1.0 / trunc
    B = block_size
    for j in range(start, min(stop, n)):
        s = slots[j]
        ox = block_coords[s, 0] * B
        oy = block_coords[s, 1] * B
        oz = block_coords[s, 2] * B
        updated = 0
        negative = 0
        for lx in range(B):
            X = (ox + lx) * voxel_size
            for ly in range(B):
                Y = (oy + ly) * voxel_size
                # the part of the camera coordinates that is constant along z
                bx = world_to_cam[0, 0] * X + world_to_cam[0, 1] * Y + world_to_cam[0, 3]
                by = world_to_cam[1, 0] * X + world_to_cam[1, 1] * Y + world_to_cam[1, 3]
                bz = world_to_cam[2, 0] * X + world_to_cam[2, 1] * Y + world_to_cam[2, 3]
                for lz in range(B):
                    Z = (oz + lz) * voxel_size
                    z = bz + world_to_cam[2, 2] * Z
                    if z <= 0.0:
                        continue
                    xc = bx + world_to_cam[0, 2] * Z
                    px = np.int64(np.floor(fx * xc / z + cx + 0.5))
                    if px < 0 or px >= W:
                        continue
                    yc = by + world_to_cam[1, 2] * Z
                    py = np.int64(np.floor(fy * yc / z + cy + 0.5))
                    if py < 0 or py >= H:
                        continue
                    d = depth[py, px]
                    if not (d > 0.0) or d > max_depth:
                        continue
                    diff = d - z
                    if diff < -trunc:
                        continue
                    dist = diff * inv_trunc
                    if dist > 1.0:
                        dist = 1.0
                    dq = np.int64(np.floor(dist * DIST_SCALE + 0.5))
                    idx = (lx * B + ly) * B + lz
                    tsdf_sum[s, idx] += weight_q * dq
                    w_new = weight_sum[s, idx] + weight_q
                    weight_sum[s, idx] = w_new
                    if w_new < 0:
                        negative += 1
                    if use_color:
                        for ch in range(3):
                            color_sum[s, idx, ch] += weight_q * np.int64(color[py, px, ch])
                    updated += 1
        alive = 0
        for idx in range(B * B * B):
            if weight_sum[s, idx] > 0:
                alive += 1
        stats[j, 0] = updated
        stats[j, 1] = negative
        stats[j, 2] = alive


@njit(cache=True, nogil=True)
def read_tsdf(slots, tsdf_sum, weight_sum):
    """(n, B^3) float32 tsdf (sum / weight, in units of the truncation) and (n, B^3) bool
    observed mask of the blocks ``slots``; unobserved voxels read 1 (free)."""
    n = slots.shape[0]
    m = tsdf_sum.shape[1]
    tsdf = np.ones((n, m), dtype=np.float32)
    observed = np.zeros((n, m), dtype=np.bool_)
    for j in range(n):
        s = slots[j]
        for i in range(m):
            w = weight_sum[s, i]
            if w > 0:
                tsdf[j, i] = np.float32(tsdf_sum[s, i] / (w * np.float64(DIST_SCALE)))
                observed[j, i] = True
    return tsdf, observed
