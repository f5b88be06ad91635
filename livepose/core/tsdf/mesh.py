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


def _empty_mesh(color: bool):
    import trimesh

    mesh = trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), process=False)
    return mesh


def extract_mesh(volume, chunk: int = CHUNK):
    """The zero level set of ``volume`` as a ``trimesh.Trimesh`` in world metres.

    Faces are wound so that normals point to the positive (free, camera) side.
    Vertex colours (RGBA uint8) when the volume has colour.
    """
    import trimesh
    from scipy.ndimage import map_coordinates
    from skimage.measure import marching_cubes

    keys, slots = volume._sorted_slots()
    if slots.size == 0:
        return _empty_mesh(volume.color)
    B = volume.block_size
    tsdf_all, observed_all = K_.read_tsdf(slots, volume._tsdf_sum, volume._weight_sum)
    tsdf_all = tsdf_all.reshape(-1, B, B, B)
    observed_all = observed_all.reshape(-1, B, B, B)
    rgb_all = None
    if volume._color_sum is not None:
        w = volume._weight_sum[slots].astype(np.float32)
        rgb_all = volume._color_sum[slots].astype(np.float32) / np.maximum(w, 1.0)[..., None]
        rgb_all = rgb_all.reshape(-1, B, B, B, 3)

    coords = volume._coords[slots]
    row_of = {k: i for i, k in enumerate(keys.tolist())}
    chunk_ids = np.floor_divide(coords, chunk)
    chunks = np.unique(chunk_ids, axis=0)
    n = chunk * B + 1  # dense samples per axis: own blocks plus one neighbour layer

    all_v, all_f, all_c = [], [], []
    n_vertices = 0
    offsets = np.array([(a, b, c) for a in range(chunk + 1) for b in range(chunk + 1) for c in range(chunk + 1)])
    for cid in chunks:
        base_block = cid * chunk
        rows, places = [], []
        for off, key in zip(offsets.tolist(), K_.pack_keys(base_block + offsets).tolist()):
            r = row_of.get(key)
            if r is not None:
                rows.append(r)
                places.append(off)
        # cubes need an observed voxel in the chunk's own blocks to exist at all
        if not any(max(p) < chunk for p in places):
            continue
        tsdf = np.ones((n, n, n), dtype=np.float32)
        obs = np.zeros((n, n, n), dtype=bool)
        rgb = np.zeros((n, n, n, 3), dtype=np.float32) if rgb_all is not None else None
        for r, (a, b, c) in zip(rows, places):
            sa, sb, sc = a * B, b * B, c * B
            ea, eb, ec = min(sa + B, n), min(sb + B, n), min(sc + B, n)
            tsdf[sa:ea, sb:eb, sc:ec] = tsdf_all[r, : ea - sa, : eb - sb, : ec - sc]
            obs[sa:ea, sb:eb, sc:ec] = observed_all[r, : ea - sa, : eb - sb, : ec - sc]
            if rgb is not None:
                rgb[sa:ea, sb:eb, sc:ec] = rgb_all[r, : ea - sa, : eb - sb, : ec - sc]
        cube_ok = (
            obs[:-1, :-1, :-1] & obs[1:, :-1, :-1] & obs[:-1, 1:, :-1] & obs[:-1, :-1, 1:]
            & obs[1:, 1:, :-1] & obs[1:, :-1, 1:] & obs[:-1, 1:, 1:] & obs[1:, 1:, 1:]
        )
        if not cube_ok.any():
            continue
        corner_used = np.zeros_like(obs)
        for da in (0, 1):
            for db in (0, 1):
                for dc in (0, 1):
                    corner_used[da : n - 1 + da, db : n - 1 + db, dc : n - 1 + dc] |= cube_ok
        vals = tsdf[corner_used]
        if not (vals.min() < 0.0 < vals.max()):
            continue
        # scikit-image meshes the cube with origin o when mask[o + (1, 1, 1)] is set
        mask = np.zeros_like(obs)
        mask[1:, 1:, 1:] = cube_ok
        try:
            verts, faces, _, _ = marching_cubes(tsdf, level=0.0, mask=mask, allow_degenerate=False)
        except (ValueError, RuntimeError):  # no crossing inside the masked cubes
            continue
        if faces.shape[0] == 0:
            continue
        if rgb is not None:
            col = np.stack([map_coordinates(rgb[..., ch], verts.T, order=1, mode="nearest") for ch in range(3)], 1)
            all_c.append(col)
        all_v.append((verts + base_block * B) * volume.voxel_size)
        all_f.append(faces + n_vertices)
        n_vertices += verts.shape[0]

    if not all_v:
        return _empty_mesh(volume.color)
    vertices = np.concatenate(all_v).astype(np.float64)
    faces = np.concatenate(all_f).astype(np.int64)
    colors = None
    if all_c:
        rgb8 = np.clip(np.rint(np.concatenate(all_c)), 0, 255).astype(np.uint8)
        colors = np.concatenate([rgb8, np.full((rgb8.shape[0], 1), 255, np.uint8)], 1)
    mesh = trimesh.Trimesh(vertices, faces, vertex_colors=colors, process=False)
    mesh.merge_vertices()  # vertices on chunk faces were made by both chunks
    return mesh
