"""Marching cubes over the blocks of a :class:`~livepose.core.tsdf.volume.TSDFVolume`.

Why chunks: a dense grid of a 20 m x 20 m x 3 m scene at 2 cm would need 150 M voxels;
instead blocks are grouped into chunks of ``CHUNK`` blocks per axis, each chunk is made
dense (plus the one-voxel layer of its +x/+y/+z neighbours, so cubes that straddle
chunks are meshed exactly once) and handed to scikit-image's Lewiner marching cubes.

Why a mask: a cube is meshed only when all 8 corners are observed. Unobserved space
therefore never produces faces (neither at the unobserved/free boundary nor behind the
truncation band).
"""

from __future__ import annotations

import numpy as np

from livepose.core.tsdf import _kernels as K_

CHUNK = 4  # blocks per chunk edge


def _empty_mesh():
    import trimesh

    return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), process=False)


def _chunk_members(coords: np.ndarray, chunk: int):
    """For every chunk: the blocks it needs (its own, and the +1 neighbour layers).

    Returns (chunk ids (C, 3), start offsets (C + 1,), rows (M,), places (M, 3)); the
    members of chunk i are rows[start[i]:start[i + 1]].
    """
    own = np.floor_divide(coords, chunk)
    place = coords - own * chunk
    ids, rows, places = [own], [np.arange(coords.shape[0])], [place]
    for e in [(a, b, c) for a in (0, 1) for b in (0, 1) for c in (0, 1)][1:]:
        e = np.asarray(e)
        # a block at place 0 along the axes of e is the neighbour layer of the chunk below
        sel = np.all((place == 0) | (e == 0), axis=1)
        ids.append(own[sel] - e)
        rows.append(np.flatnonzero(sel))
        places.append(place[sel] + e * chunk)
    ids, rows, places = np.concatenate(ids), np.concatenate(rows), np.concatenate(places)
    keys = K_.pack_keys(ids)
    order = np.argsort(keys, kind="stable")
    keys, ids, rows, places = keys[order], ids[order], rows[order], places[order]
    first = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
    start = np.r_[first, keys.shape[0]]
    return ids[first], start, rows, places


def _vertex_colors(volume, keys: np.ndarray, slots: np.ndarray, vertices_vox: np.ndarray) -> np.ndarray:
    """RGBA uint8 per vertex: linear between the two observed voxels of its grid edge."""
    B = volume.block_size
    lo = np.floor(vertices_vox + 1e-6).astype(np.int64)
    t = vertices_vox - lo
    axis = np.argmax(t, axis=1)
    frac = t[np.arange(t.shape[0]), axis]
    hi = lo.copy()
    hi[np.arange(t.shape[0]), axis] += (frac > 1e-6).astype(np.int64)

    def rgb_at(ijk: np.ndarray) -> np.ndarray:
        blocks = np.floor_divide(ijk, B)
        local = ijk - blocks * B
        row = np.searchsorted(keys, K_.pack_keys(blocks))
        row = np.minimum(row, keys.shape[0] - 1)
        slot = slots[row]
        idx = (local[:, 0] * B + local[:, 1]) * B + local[:, 2]
        w = np.maximum(volume._weight_sum[slot, idx].astype(np.float64), 1.0)
        return volume._color_sum[slot, idx].astype(np.float64) / w[:, None]

    rgb = rgb_at(lo) * (1.0 - frac)[:, None] + rgb_at(hi) * frac[:, None]
    rgb8 = np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
    return np.concatenate([rgb8, np.full((rgb8.shape[0], 1), 255, np.uint8)], 1)


def dirty_chunk_keys(block_keys: np.ndarray, chunk: int = CHUNK) -> np.ndarray:
    """Sorted unique keys of the chunks whose mesh piece may depend on the blocks ``block_keys``.

    A block belongs to its own chunk and, when it lies on the chunk's low face along some
    axes, to the neighbour layers of the chunks below along those axes (the mirror of
    :func:`_chunk_members`), so those are the chunks to mesh again when it changed.
    """
    if block_keys.size == 0:
        return np.zeros(0, dtype=np.int64)
    coords = K_.unpack_keys(np.unique(block_keys))
    own = np.floor_divide(coords, chunk)
    place = coords - own * chunk
    out = [K_.pack_keys(own)]
    for e in [(a, b, c) for a in (0, 1) for b in (0, 1) for c in (0, 1)][1:]:
        e = np.asarray(e)
        sel = np.all((place == 0) | (e == 0), axis=1)
        if sel.any():
            out.append(K_.pack_keys(own[sel] - e))
    return np.unique(np.concatenate(out))


def _mesh_chunk(volume, member_slots: np.ndarray, places: np.ndarray, origin_vox: np.ndarray, chunk: int):
    """Marching cubes of one chunk: (vertices (V, 3) float64 in voxel units, faces (F, 3)), or None."""
    from skimage.measure import marching_cubes

    tsdf, mask, crossing = K_.dense_chunk_from_sums(
        member_slots, places, volume._tsdf_sum, volume._weight_sum, volume.block_size, chunk
    )
    if not crossing:
        return None
    try:
        verts, faces, _, _ = marching_cubes(tsdf, level=0.0, mask=mask, allow_degenerate=False)
    except (ValueError, RuntimeError):  # no crossing inside the masked cubes
        return None
    if faces.shape[0] == 0:
        return None
    return verts.astype(np.float64) + origin_vox, faces


_M1, _M2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)


def splitmix64(x: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser on uint64 arrays (wrapping arithmetic)."""
    x = x ^ (x >> np.uint64(30))
    x = x * _M1
    x = x ^ (x >> np.uint64(27))
    x = x * _M2
    return x ^ (x >> np.uint64(31))


def merge_duplicate_vertices(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mask (V',) int64, inverse (V,) int64) of ``trimesh.Trimesh.merge_vertices``, computed faster.

    The same rule as trimesh (positions rounded to ``trimesh.tol.merge`` digits, the
    referenced vertices grouped by equal rounded rows, kept in the order of their first
    occurrence), so ``vertices[mask]`` and ``inverse[faces]`` are exactly what
    ``merge_vertices`` leaves; but the rows are grouped in one compiled pass through a
    hash table of the rounded rows (which compares whole rows, so a hash collision
    only costs a probe), not by trimesh's row-bytes sort.
    """
    import trimesh

    digits = trimesh.util.decimal_to_digits(trimesh.tol.merge)
    referenced = np.zeros(len(vertices), dtype=bool)
    referenced[faces] = True
    ref_rows = np.nonzero(referenced)[0]
    if len(ref_rows) == 0:
        return ref_rows, np.zeros(len(vertices), dtype=np.int64)
    stacked = np.ascontiguousarray((vertices[ref_rows] * (10**digits)).round().astype(np.int64))
    u, i = K_.first_of_equal_rows(stacked)
    inverse = np.zeros(len(vertices), dtype=np.int64)
    inverse[ref_rows] = i
    return ref_rows[u], inverse


def extract_mesh(volume, chunk: int = CHUNK, incremental: bool = True):
    """The zero level set of ``volume`` as a ``trimesh.Trimesh`` in world metres.

    Faces are wound so that normals point to the positive (free, camera) side.
    Vertex colours (RGBA uint8) when the volume has colour.

    Incremental (``incremental`` and the default ``chunk``): the volume keeps the mesh
    piece (and vertex colours) of every chunk from the previous extraction and the keys of
    the blocks that integrate / deintegrate touched since; only the chunks that depend on
    a touched block (:func:`dirty_chunk_keys`) are meshed again. A piece is a pure
    function of its chunk's blocks and the pieces are assembled in chunk-key order, so
    the mesh is identical, array for array, to a from-scratch extraction.
    """
    import trimesh

    use_cache = incremental and chunk == CHUNK
    old_cache = volume._mesh_cache if use_cache else None
    dirty = volume._take_dirty_keys() if use_cache else None
    if use_cache:
        volume._mesh_cache = None  # until this extraction completes
    keys, slots = volume._sorted_slots()
    if slots.size == 0:
        if use_cache:
            volume._mesh_cache = {}
        return _empty_mesh()
    B = volume.block_size
    chunk_ids, start, rows, places = _chunk_members(volume._coords[slots], chunk)
    chunk_keys = K_.pack_keys(chunk_ids)
    # a chunk with only neighbour layers has no cube with all 8 corners: it is never meshed
    own_block = np.all(places < chunk, axis=1)
    has_own = np.add.reduceat(own_block.astype(np.int64), start[:-1]) > 0
    if old_cache is None:
        redo = has_own
    else:
        known = np.fromiter((k in old_cache for k in chunk_keys.tolist()), dtype=bool, count=chunk_keys.shape[0])
        redo = has_own & (~known | np.isin(chunk_keys, dirty_chunk_keys(dirty, chunk)))
    with_color = volume._color_sum is not None
    new_pieces: dict[int, tuple] = {}
    for i in np.flatnonzero(redo).tolist():
        a, b = start[i], start[i + 1]
        new_pieces[int(chunk_keys[i])] = _mesh_chunk(volume, slots[rows[a:b]], places[a:b], chunk_ids[i] * chunk * B, chunk)
    if with_color:
        made = [k for k, p in new_pieces.items() if p is not None]
        if made:
            colors = _vertex_colors(volume, keys, slots, np.concatenate([new_pieces[k][0] for k in made]))
            ends = np.cumsum([new_pieces[k][0].shape[0] for k in made])
            for k, c in zip(made, np.split(colors, ends[:-1])):
                new_pieces[k] = new_pieces[k] + (c,)

    cache: dict[int, tuple] = {}
    all_v, all_f, all_c = [], [], []
    n_vertices = 0
    for i, key in enumerate(chunk_keys.tolist()):
        if not has_own[i]:
            continue
        piece = new_pieces[key] if redo[i] else old_cache[key]
        cache[key] = piece
        if piece is None:
            continue
        all_v.append(piece[0])
        all_f.append(piece[1] + n_vertices)
        if with_color:
            all_c.append(piece[2])
        n_vertices += piece[0].shape[0]
    if use_cache:
        volume._mesh_cache = cache
    volume.last_mesh_stats = {"n_chunks": int(has_own.sum()), "n_meshed": int(redo.sum())}

    if not all_v:
        return _empty_mesh()
    vertices = np.concatenate(all_v) * volume.voxel_size
    faces = np.concatenate(all_f).astype(np.int64)
    # vertices on chunk faces were made by both chunks: merged as trimesh's merge_vertices does
    mask, inverse = merge_duplicate_vertices(vertices, faces)
    colors = np.concatenate(all_c)[mask] if with_color else None
    return trimesh.Trimesh(vertices[mask], inverse[faces], vertex_colors=colors, process=False)
