"""numba kernels of the TSDF engine (compiled once, cached on disk with ``cache=True``).

Why integers: a voxel stores the *sums* ``sum(w_q * d_q)`` and ``sum(w_q)`` (int32, and
``sum(w_q * rgb)`` for colour) of quantised weights ``w_q`` and quantised distances
``d_q``: 8 bytes per voxel (20 with colour), the same as a float32 TSDF. Integer addition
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
#: (about 1e-3: 0.06 mm at 2 cm voxels, far below sensor noise)
DIST_SCALE = 1 << 10
#: one unit of weight in the stored sums is 1/WEIGHT_SCALE
WEIGHT_SCALE = 1 << 4
#: the int32 sums cannot overflow while a voxel's weight stays below this (131072 frames of weight 1)
MAX_WEIGHT_Q = (2**31 - 1) // max(DIST_SCALE, 255)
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


@njit(cache=True, nogil=True, inline="always")
def _point_block_key(cam_to_world, xc, yc, z, inv_vs, block_size):
    """The packed key of the block holding camera point (xc, yc, z) in the world (nearest voxel)."""
    key = 0
    for a in range(3):
        w = cam_to_world[a, 0] * xc + cam_to_world[a, 1] * yc + cam_to_world[a, 2] * z + cam_to_world[a, 3]
        ijk = np.int64(np.floor(w * inv_vs + 0.5))
        b = ijk // block_size  # floor division, also for negatives
        key = (key << KEY_BITS) | (b + KEY_OFFSET)
    return key


@njit(cache=True, nogil=True)
def touched_block_keys(depth, K, cam_to_world, voxel_size, block_size, trunc, max_depth, stride, n_samples):
    """Keys of the blocks that the truncation band of one depth map passes through.

    depth (H, W) float32 metres; K (3, 3); cam_to_world (4, 4) camera-to-world (metres,
    OpenCV axes). Every ``stride``-th pixel is sampled at ``n_samples`` depths evenly
    spread over [d - trunc, d + trunc]. Returns the (M,) int64 keys, sorted and unique
    (deduplicated here: a frame's samples repeat a few hundred blocks thousands of
    times, and ``np.unique`` of the raw list cost more than finding them).

    The set depends on this frame alone, which is what makes de-integration exact: a
    frame writes only into the blocks it touches itself.
    """
    H, W = depth.shape
    rows = (H + stride - 1) // stride
    cols = (W + stride - 1) // stride
    out = np.empty(rows * cols * n_samples, dtype=np.int64)
    n = 0
    last = -1  # keys are >= 0: a run of samples in one block is written once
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
            for s in range(n_samples):
                z = d - trunc + step * s
                if z <= 0.0:
                    continue
                key = _point_block_key(cam_to_world, rx * z, ry * z, z, inv_vs, block_size)
                if key != last and key >= 0:  # (< 0: beyond the key range, dropped as before)
                    out[n] = key
                    n += 1
                    last = key
    return _sorted_unique(out[:n])


@njit(cache=True, nogil=True)
def _sorted_unique(keys):
    """(M,) int64 -> its distinct values, sorted."""
    if keys.shape[0] == 0:
        return keys.copy()
    s = np.sort(keys)
    out = np.empty_like(s)
    out[0] = s[0]
    n = 1
    for i in range(1, s.shape[0]):
        if s[i] != out[n - 1]:
            out[n] = s[i]
            n += 1
    return out[:n].copy()


@njit(cache=True, nogil=True)
def carved_block_keys(depth, K, cam_to_world, voxel_size, block_size, trunc, max_depth, stride, step, n_max):
    """Keys of the blocks that one depth map's rays pass through, from the camera to the
    far end of the truncation band (free-space carving, as KinectFusion and Zeng's
    tsdf-fusion update every voxel in front of the surface).

    Every ``stride``-th pixel with valid depth d is sampled at z = d + trunc, then every
    ``step`` metres towards the camera, and once just in front of it (z = 1e-4 m);
    ``n_max`` >= the samples of the longest ray (d = max_depth). Returns (M,) int64,
    -1 where nothing was hit (duplicates kept). Like :func:`touched_block_keys`, the
    set depends on this frame alone, so de-integration stays exact.
    """
    H, W = depth.shape
    rows = (H + stride - 1) // stride
    cols = (W + stride - 1) // stride
    out = np.full(rows * cols * n_max, -1, dtype=np.int64)
    fx = K[0, 0]
    fy = K[1, 1]
    cx = K[0, 2]
    cy = K[1, 2]
    inv_vs = 1.0 / voxel_size
    for r in range(rows):
        v = r * stride
        for c in range(cols):
            u = c * stride
            d = depth[v, u]
            if not (d > 0.0) or d > max_depth:
                continue
            rx = (u - cx) / fx
            ry = (v - cy) / fy
            base = (r * cols + c) * n_max
            far = d + trunc
            for s in range(n_max):
                z = far - step * s
                last = z <= 1e-4
                if last:
                    z = 1e-4
                out[base + s] = _point_block_key(cam_to_world, rx * z, ry * z, z, inv_vs, block_size)
                if last:
                    break
    return out


@njit(cache=True, nogil=True, inline="always")
def _voxel_term(d, z, trunc, inv_trunc, max_depth):
    """(valid, quantised distance) of one depth reading d for a voxel at depth z (the rule of :func:`update_blocks`)."""
    if not (d > 0.0) or d > max_depth:
        return False, np.int32(0)
    diff = d - z
    if diff < -trunc:
        return False, np.int32(0)
    dist = diff * inv_trunc
    if dist > 1.0:
        dist = 1.0
    return True, np.int32(np.floor(dist * DIST_SCALE + 0.5))


@njit(cache=True, nogil=True, inline="always")
def _voxel_pixel(P, cu, cv, cz, Z, H, W):
    """(seen, z, px, py): the voxel centre at height Z of a column whose z-constant parts of the
    projection ``P`` (3, 4) are cu, cv, cz, projected and rounded to the nearest pixel of an
    H x W image; seen is False when it is behind the camera or outside the image."""
    z = cz + P[2, 2] * Z
    if z <= 0.0:
        return False, z, np.int64(0), np.int64(0)
    inv_z = 1.0 / z
    u = (cu + P[0, 2] * Z) * inv_z + 0.5
    if not (u >= 0.0 and u < W):
        return False, z, np.int64(0), np.int64(0)
    v = (cv + P[1, 2] * Z) * inv_z + 0.5
    if not (v >= 0.0 and v < H):
        return False, z, np.int64(0), np.int64(0)
    return True, z, np.int64(u), np.int64(v)  # u, v >= 0: truncation is floor


@njit(cache=True, nogil=True, inline="always")
def _observed_count(weight_sum, s):
    """Voxels of block slot ``s`` with a positive weight."""
    alive = 0
    for idx in range(weight_sum.shape[1]):
        if weight_sum[s, idx] > 0:
            alive += 1
    return alive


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
    projection,
    voxel_size,
    block_size,
    trunc,
    max_depth,
    weight_q,
):
    """Add (``weight_q`` > 0) or remove (< 0) one frame in the blocks ``slots[start:stop]``.

    ``projection`` (3, 4) is K @ world-to-camera. For each voxel centre
    ``ijk * voxel_size``: project, round to the nearest pixel, keep the voxel when it is
    in the image, z > 0, 0 < d <= max_depth and d - z >= -trunc, then add
    ``weight_q * round(min(1, (d - z) / trunc) * DIST_SCALE)`` to its tsdf sum,
    ``weight_q`` to its weight sum and ``weight_q * rgb`` to its colour sums.

    Writes per slot into ``stats`` (n, 4): voxels updated, voxels whose weight went
    negative, voxels with a positive weight afterwards, voxels past MAX_WEIGHT_Q.
    The int32 sums wrap like modular integers, so adding the same terms back restores
    them exactly even after an overflow was flagged.
    """
    H, W = depth.shape
    n = slots.shape[0]
    inv_trunc = 1.0 / trunc
    B = block_size
    P = projection
    wq32 = np.int32(weight_q)
    for j in range(start, min(stop, n)):
        s = slots[j]
        ox = block_coords[s, 0] * B
        oy = block_coords[s, 1] * B
        oz = block_coords[s, 2] * B
        updated = 0
        negative = 0
        overflow = 0
        for lx in range(B):
            X = (ox + lx) * voxel_size
            for ly in range(B):
                Y = (oy + ly) * voxel_size
                # the parts of the projection that are constant along z
                cu = P[0, 0] * X + P[0, 1] * Y + P[0, 3]
                cv = P[1, 0] * X + P[1, 1] * Y + P[1, 3]
                cz = P[2, 0] * X + P[2, 1] * Y + P[2, 3]
                row = (lx * B + ly) * B
                for lz in range(B):
                    Z = (oz + lz) * voxel_size
                    seen, z, px, py = _voxel_pixel(P, cu, cv, cz, Z, H, W)
                    if not seen:
                        continue
                    ok, dq = _voxel_term(depth[py, px], z, trunc, inv_trunc, max_depth)
                    if not ok:
                        continue
                    idx = row + lz
                    tsdf_sum[s, idx] += wq32 * dq
                    w_new = weight_sum[s, idx] + wq32
                    weight_sum[s, idx] = w_new
                    if w_new < 0:
                        negative += 1
                    elif w_new > MAX_WEIGHT_Q:
                        overflow += 1
                    if use_color:
                        color_sum[s, idx, 0] += wq32 * np.int32(color[py, px, 0])
                        color_sum[s, idx, 1] += wq32 * np.int32(color[py, px, 1])
                        color_sum[s, idx, 2] += wq32 * np.int32(color[py, px, 2])
                    updated += 1
        alive = _observed_count(weight_sum, s)
        stats[j, 0] = updated
        stats[j, 1] = negative
        stats[j, 2] = alive
        stats[j, 3] = overflow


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


@njit(cache=True, nogil=True)
def _cube_mask(tsdf, obs):
    """The mask scikit-image wants (``mask[o + 1]`` = all 8 corners of the cube at ``o``
    observed) for a dense (N, N, N) chunk, and whether a masked cube has a sign change."""
    n = tsdf.shape[0]
    mask = np.zeros((n, n, n), dtype=np.bool_)
    crossing = False
    for a in range(n - 1):
        for b in range(n - 1):
            for c in range(n - 1):
                ok = True
                lo = np.float32(1.0)
                hi = np.float32(-1.0)
                for da in range(2):
                    for db in range(2):
                        for dc in range(2):
                            if not obs[a + da, b + db, c + dc]:
                                ok = False
                            v = tsdf[a + da, b + db, c + dc]
                            lo = min(lo, v)
                            hi = max(hi, v)
                if ok:
                    mask[a + 1, b + 1, c + 1] = True
                    if lo < 0.0 and hi >= 0.0:
                        crossing = True
    return mask, crossing


@njit(cache=True, nogil=True)
def dense_chunk(rows, places, tsdf_blocks, observed_blocks, block_size, chunk):
    """One chunk made dense for marching cubes.

    ``rows`` index blocks in ``tsdf_blocks`` / ``observed_blocks`` (n, B, B, B); ``places``
    (n, 3) are their block offsets inside the chunk (0..chunk; offset ``chunk`` is the
    neighbour layer beyond the +x/+y/+z faces). Returns the (N, N, N) tsdf (1 where
    unobserved), the mask scikit-image wants (``mask[o + 1]`` = all 8 corners of the
    cube at ``o`` observed) and whether a masked cube has a sign change.
    """
    B = block_size
    n = chunk * B + 1
    tsdf = np.ones((n, n, n), dtype=np.float32)
    obs = np.zeros((n, n, n), dtype=np.bool_)
    for r in range(rows.shape[0]):
        row = rows[r]
        sa = places[r, 0] * B
        sb = places[r, 1] * B
        sc = places[r, 2] * B
        for a in range(min(B, n - sa)):
            for b in range(min(B, n - sb)):
                for c in range(min(B, n - sc)):
                    tsdf[sa + a, sb + b, sc + c] = tsdf_blocks[row, a, b, c]
                    obs[sa + a, sb + b, sc + c] = observed_blocks[row, a, b, c]
    mask, crossing = _cube_mask(tsdf, obs)
    return tsdf, mask, crossing


@njit(cache=True, nogil=True)
def dense_chunk_from_sums(member_slots, places, tsdf_sum, weight_sum, block_size, chunk):
    """:func:`dense_chunk` read straight from the integer sums of the member blocks.

    ``member_slots`` (n,) are pool slots, ``places`` (n, 3) their block offsets inside
    the chunk. The read-out is :func:`read_tsdf`'s (same arithmetic, so the same
    float32 values); reading only a chunk's own blocks lets an incremental extraction
    touch only the chunks that changed.
    """
    B = block_size
    n = chunk * B + 1
    tsdf = np.ones((n, n, n), dtype=np.float32)
    obs = np.zeros((n, n, n), dtype=np.bool_)
    for r in range(member_slots.shape[0]):
        s = member_slots[r]
        sa = places[r, 0] * B
        sb = places[r, 1] * B
        sc = places[r, 2] * B
        for a in range(min(B, n - sa)):
            for b in range(min(B, n - sb)):
                for c in range(min(B, n - sc)):
                    i = (a * B + b) * B + c
                    w = weight_sum[s, i]
                    if w > 0:
                        tsdf[sa + a, sb + b, sc + c] = np.float32(tsdf_sum[s, i] / (w * np.float64(DIST_SCALE)))
                        obs[sa + a, sb + b, sc + c] = True
    mask, crossing = _cube_mask(tsdf, obs)
    return tsdf, mask, crossing


@njit(cache=True, nogil=True)
def first_of_equal_rows(rows):
    """Group the (N, 3) int64 ``rows`` by equal value: (the first row of each group, in
    order of first occurrence; per row, its group's number in that order)."""
    n = rows.shape[0]
    size = 1
    while size < 2 * n:
        size *= 2
    table = np.full(size, -1, dtype=np.int64)  # -> the first row of a group
    group = np.empty(n, dtype=np.int64)
    first = np.empty(n, dtype=np.int64)
    n_groups = 0
    for r in range(n):
        a, b, c = rows[r, 0], rows[r, 1], rows[r, 2]
        h = (a * -7046029254386353131) ^ (b * -4658895280553007687) ^ (c * 6364136223846793005)
        h ^= (h >> 29) & 0x7FFFFFFFF
        slot = h & (size - 1)
        while True:
            f = table[slot]
            if f < 0:
                table[slot] = r
                group[r] = n_groups
                first[n_groups] = r
                n_groups += 1
                break
            if rows[f, 0] == a and rows[f, 1] == b and rows[f, 2] == c:
                group[r] = group[f]
                break
            slot = (slot + 1) & (size - 1)
    return first[:n_groups].copy(), group


@njit(cache=True, nogil=True)
def changed_pixels_table(depth_old, depth_new, color_old, color_new, use_color):
    """(number of pixels whose reading (or colour) differs, their (H + 1, W + 1) int64
    summed-area table) for :func:`replace_blocks`; one pass instead of numpy's five."""
    H, W = depth_old.shape
    sat = np.zeros((H + 1, W + 1), dtype=np.int64)
    total = 0
    for r in range(H):
        row = 0
        for c in range(W):
            diff = depth_old[r, c] != depth_new[r, c]
            if use_color and not diff:
                diff = (color_old[r, c, 0] != color_new[r, c, 0] or color_old[r, c, 1] != color_new[r, c, 1]
                        or color_old[r, c, 2] != color_new[r, c, 2])
            row += diff
            sat[r + 1, c + 1] = sat[r, c + 1] + row
        total += row
    return total, sat


@njit(cache=True, nogil=True)
def merge_roles(keys_old, keys_new):
    """The union of two sorted unique key lists, and per key 1 (only in the first), 2 (only
    in the second) or 3 (in both): the block roles of :func:`replace_blocks`."""
    n_old, n_new = keys_old.shape[0], keys_new.shape[0]
    keys = np.empty(n_old + n_new, dtype=np.int64)
    roles = np.empty(n_old + n_new, dtype=np.int64)
    i = j = n = 0
    while i < n_old or j < n_new:
        if j == n_new or (i < n_old and keys_old[i] < keys_new[j]):
            keys[n] = keys_old[i]
            roles[n] = 1
            i += 1
        elif i == n_old or keys_new[j] < keys_old[i]:
            keys[n] = keys_new[j]
            roles[n] = 2
            j += 1
        else:
            keys[n] = keys_old[i]
            roles[n] = 3
            i += 1
            j += 1
        n += 1
    return keys[:n].copy(), roles[:n].copy()


@njit(cache=True, nogil=True)
def replace_blocks(
    stats,
    start,
    stop,
    slots,
    roles,
    block_coords,
    tsdf_sum,
    weight_sum,
    color_sum,
    depth_old,
    depth_new,
    color_old,
    color_new,
    use_color,
    changed_sat,
    projection,
    voxel_size,
    block_size,
    trunc,
    max_depth,
    weight_q,
):
    """Swap one camera's depth map for another in the blocks ``slots[start:stop]``, in one pass.

    The same sums as :func:`update_blocks` removing ``depth_old`` (``weight_q`` > 0) from
    the blocks whose ``roles`` bit 1 is set and adding ``depth_new`` to those with bit 2
    (both maps seen from the one ``projection``, (3, 4) = K @ world-to-camera): the
    difference of the two terms is added, in wrapping int32 arithmetic, which equals the
    two additions. Why: a re-rendered view differs from what is fused in a few pixels;
    a voxel of a role-3 block whose pixel holds the same reading (and colour) in both
    maps gets back its own sums and is skipped, and so is a role-3 block whose projected
    box (its corner voxel centres, 2 pixels wider) covers no pixel of ``changed_sat``
    ((H + 1, W + 1) summed-area table of the pixels that differ). ``weight_q`` < 0
    undoes a call. ``stats`` (n, 5): voxels updated, voxels with a negative weight,
    voxels with a positive weight afterwards, voxels past MAX_WEIGHT_Q, 1 if the block
    was visited (0: skipped, its sums are unchanged).
    """
    H, W = depth_old.shape
    n = slots.shape[0]
    inv_trunc = 1.0 / trunc
    B = block_size
    P = projection
    wq32 = np.int32(weight_q)
    for j in range(start, min(stop, n)):
        s = slots[j]
        role = roles[j]
        ox = block_coords[s, 0] * B
        oy = block_coords[s, 1] * B
        oz = block_coords[s, 2] * B
        if role == 3:  # skip the block when no pixel under its projected box changed
            near = False
            umin = np.inf
            umax = -np.inf
            vmin = np.inf
            vmax = -np.inf
            for cx in range(2):
                X = (ox + cx * (B - 1)) * voxel_size
                for cy in range(2):
                    Y = (oy + cy * (B - 1)) * voxel_size
                    for cz in range(2):
                        Z = (oz + cz * (B - 1)) * voxel_size
                        zc = P[2, 0] * X + P[2, 1] * Y + P[2, 2] * Z + P[2, 3]
                        if zc <= 1e-3:
                            near = True
                            continue
                        uc = (P[0, 0] * X + P[0, 1] * Y + P[0, 2] * Z + P[0, 3]) / zc
                        vc = (P[1, 0] * X + P[1, 1] * Y + P[1, 2] * Z + P[1, 3]) / zc
                        umin = min(umin, uc)
                        umax = max(umax, uc)
                        vmin = min(vmin, vc)
                        vmax = max(vmax, vc)
            if not near:
                u0 = int(min(max(np.floor(umin) - 2.0, 0.0), W))
                u1 = int(min(max(np.ceil(umax) + 3.0, 0.0), W))
                v0 = int(min(max(np.floor(vmin) - 2.0, 0.0), H))
                v1 = int(min(max(np.ceil(vmax) + 3.0, 0.0), H))
                count = changed_sat[v1, u1] - changed_sat[v0, u1] - changed_sat[v1, u0] + changed_sat[v0, u0]
                if count == 0:
                    stats[j, 0] = 0
                    stats[j, 1] = 0
                    stats[j, 2] = -1  # not counted: the block keeps its sums
                    stats[j, 3] = 0
                    stats[j, 4] = 0
                    continue
        use_old = (role & 1) != 0
        use_new = (role & 2) != 0
        updated = 0
        negative = 0
        overflow = 0
        for lx in range(B):
            X = (ox + lx) * voxel_size
            for ly in range(B):
                Y = (oy + ly) * voxel_size
                cu = P[0, 0] * X + P[0, 1] * Y + P[0, 3]
                cv = P[1, 0] * X + P[1, 1] * Y + P[1, 3]
                cz = P[2, 0] * X + P[2, 1] * Y + P[2, 3]
                row = (lx * B + ly) * B
                for lz in range(B):
                    Z = (oz + lz) * voxel_size
                    seen, z, px, py = _voxel_pixel(P, cu, cv, cz, Z, H, W)
                    if not seen:
                        continue
                    d_old = depth_old[py, px]
                    d_new = depth_new[py, px]
                    if use_old and use_new and d_old == d_new:
                        if not use_color:
                            continue
                        if (color_old[py, px, 0] == color_new[py, px, 0] and color_old[py, px, 1] == color_new[py, px, 1]
                                and color_old[py, px, 2] == color_new[py, px, 2]):
                            continue
                    ok_old = False
                    dq_old = np.int32(0)
                    if use_old:
                        ok_old, dq_old = _voxel_term(d_old, z, trunc, inv_trunc, max_depth)
                    ok_new = False
                    dq_new = np.int32(0)
                    if use_new:
                        ok_new, dq_new = _voxel_term(d_new, z, trunc, inv_trunc, max_depth)
                    if not (ok_old or ok_new):
                        continue
                    idx = row + lz
                    w_new = np.int64(weight_sum[s, idx])
                    if ok_old:
                        tsdf_sum[s, idx] -= wq32 * dq_old
                        w_new -= wq32
                        if w_new < 0:  # as deintegrate checks it, before the new term
                            negative += 1
                    if ok_new:
                        tsdf_sum[s, idx] += wq32 * dq_new
                        w_new += wq32
                        if w_new > MAX_WEIGHT_Q:
                            overflow += 1
                    weight_sum[s, idx] = w_new
                    if use_color:
                        for ch in range(3):
                            if ok_new:
                                color_sum[s, idx, ch] += wq32 * np.int32(color_new[py, px, ch])
                            if ok_old:
                                color_sum[s, idx, ch] -= wq32 * np.int32(color_old[py, px, ch])
                    updated += 1
        alive = _observed_count(weight_sum, s)
        stats[j, 0] = updated
        stats[j, 1] = negative
        stats[j, 2] = alive
        stats[j, 3] = overflow
        stats[j, 4] = 1


@njit(cache=True, nogil=True)
def move_blocks(
    stats,
    start,
    stop,
    slots,
    roles,
    block_coords,
    tsdf_sum,
    weight_sum,
    color_sum,
    depth_old,
    depth_new,
    color_old,
    color_new,
    use_color,
    projection_old,
    projection_new,
    voxel_size,
    block_size,
    trunc,
    max_depth,
    weight_q,
):
    """Remove one frame and add another (a moved camera: its map seen from the old and the
    new pose) in the blocks ``slots[start:stop]``, in one pass.

    The same sums as :func:`update_blocks` removing ``depth_old`` seen through
    ``projection_old`` (3, 4) from the blocks whose ``roles`` bit 1 is set, then adding
    ``depth_new`` through ``projection_new`` to those with bit 2: each voxel gets both
    terms in wrapping int32 arithmetic, which equals the two calls. Why: a bundle update
    moves hundreds of the evaluation's frames, whose old and new blocks are mostly the
    same; one visit per block instead of two. ``weight_q`` < 0 undoes a call.
    ``stats`` (n, 4) as :func:`update_blocks` (a weight below 0 is counted after the
    removal, before the addition, as :meth:`TSDFVolume.deintegrate` checks it).
    """
    H0, W0 = depth_old.shape
    H1, W1 = depth_new.shape
    n = slots.shape[0]
    inv_trunc = 1.0 / trunc
    B = block_size
    Po = projection_old
    Pn = projection_new
    wq32 = np.int32(weight_q)
    for j in range(start, min(stop, n)):
        s = slots[j]
        role = roles[j]
        use_old = (role & 1) != 0
        use_new = (role & 2) != 0
        ox = block_coords[s, 0] * B
        oy = block_coords[s, 1] * B
        oz = block_coords[s, 2] * B
        updated = 0
        negative = 0
        overflow = 0
        for lx in range(B):
            X = (ox + lx) * voxel_size
            for ly in range(B):
                Y = (oy + ly) * voxel_size
                cuo = Po[0, 0] * X + Po[0, 1] * Y + Po[0, 3]
                cvo = Po[1, 0] * X + Po[1, 1] * Y + Po[1, 3]
                czo = Po[2, 0] * X + Po[2, 1] * Y + Po[2, 3]
                cun = Pn[0, 0] * X + Pn[0, 1] * Y + Pn[0, 3]
                cvn = Pn[1, 0] * X + Pn[1, 1] * Y + Pn[1, 3]
                czn = Pn[2, 0] * X + Pn[2, 1] * Y + Pn[2, 3]
                row = (lx * B + ly) * B
                for lz in range(B):
                    Z = (oz + lz) * voxel_size
                    ok_old = False
                    dq_old = np.int32(0)
                    pxo = pyo = np.int64(0)
                    if use_old:
                        seen, z, pxo, pyo = _voxel_pixel(Po, cuo, cvo, czo, Z, H0, W0)
                        if seen:
                            ok_old, dq_old = _voxel_term(depth_old[pyo, pxo], z, trunc, inv_trunc, max_depth)
                    ok_new = False
                    dq_new = np.int32(0)
                    pxn = pyn = np.int64(0)
                    if use_new:
                        seen, z, pxn, pyn = _voxel_pixel(Pn, cun, cvn, czn, Z, H1, W1)
                        if seen:
                            ok_new, dq_new = _voxel_term(depth_new[pyn, pxn], z, trunc, inv_trunc, max_depth)
                    if not (ok_old or ok_new):
                        continue
                    idx = row + lz
                    w_new = np.int64(weight_sum[s, idx])
                    if ok_old:
                        tsdf_sum[s, idx] -= wq32 * dq_old
                        w_new -= wq32
                        if w_new < 0:
                            negative += 1
                    if ok_new:
                        tsdf_sum[s, idx] += wq32 * dq_new
                        w_new += wq32
                        if w_new > MAX_WEIGHT_Q:
                            overflow += 1
                    weight_sum[s, idx] = w_new
                    if use_color:
                        for ch in range(3):
                            if ok_new:
                                color_sum[s, idx, ch] += wq32 * np.int32(color_new[pyn, pxn, ch])
                            if ok_old:
                                color_sum[s, idx, ch] -= wq32 * np.int32(color_old[pyo, pxo, ch])
                    updated += 1
        alive = _observed_count(weight_sum, s)
        stats[j, 0] = updated
        stats[j, 1] = negative
        stats[j, 2] = alive
        stats[j, 3] = overflow
