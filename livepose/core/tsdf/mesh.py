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


def extract_mesh(volume, chunk: int = CHUNK):
    """The zero level set of ``volume`` as a ``trimesh.Trimesh`` in world metres.

    Faces are wound so that normals point to the positive (free, camera) side.
    Vertex colours (RGBA uint8) when the volume has colour.
    """
    import trimesh
    from skimage.measure import marching_cubes

    keys, slots = volume._sorted_slots()
    if slots.size == 0:
        return _empty_mesh()
    B = volume.block_size
    tsdf_all, observed_all = K_.read_tsdf(slots, volume._tsdf_sum, volume._weight_sum)
    tsdf_all = tsdf_all.reshape(-1, B, B, B)
    observed_all = observed_all.reshape(-1, B, B, B)
    chunk_ids, start, rows, places = _chunk_members(volume._coords[slots], chunk)

    all_v, all_f = [], []
    n_vertices = 0
    for i in range(chunk_ids.shape[0]):
        a, b = start[i], start[i + 1]
        if not np.any(np.all(places[a:b] < chunk, axis=1)):
            continue  # only neighbour layers: no cube of this chunk has all corners
        tsdf, mask, crossing = K_.dense_chunk(rows[a:b], places[a:b], tsdf_all, observed_all, B, chunk)
        if not crossing:
            continue
        try:
            verts, faces, _, _ = marching_cubes(tsdf, level=0.0, mask=mask, allow_degenerate=False)
        except (ValueError, RuntimeError):  # no crossing inside the masked cubes
            continue
        if faces.shape[0] == 0:
            continue
        all_v.append(verts.astype(np.float64) + chunk_ids[i] * chunk * B)
        all_f.append(faces + n_vertices)
        n_vertices += verts.shape[0]

    if not all_v:
        return _empty_mesh()
    vertices_vox = np.concatenate(all_v)
    faces = np.concatenate(all_f).astype(np.int64)
    colors = _vertex_colors(volume, keys, slots, vertices_vox) if volume._color_sum is not None else None
    mesh = trimesh.Trimesh(vertices_vox * volume.voxel_size, faces, vertex_colors=colors, process=False)
    mesh.merge_vertices()  # vertices on chunk faces were made by both chunks
    return mesh
