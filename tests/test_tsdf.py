"""The TSDF engine: fusion rule, exact de-integration, block freeing, meshes, state, errors."""

from __future__ import annotations

import numpy as np
import pytest

from livepose.core.errors import DataFormatError
from livepose.core.tsdf import TSDFVolume

H, W = 60, 80
K = np.array([[60.0, 0.0, 39.5], [0.0, 60.0, 29.5], [0.0, 0.0, 1.0]])
SPHERE_C = np.array([0.1, 0.1, 2.0])
SPHERE_R = 0.45
WALL_Z = 2.9


def look_pose(eye, target=(0.0, 0.1, 2.2)) -> np.ndarray:
    """4x4 camera-to-world (OpenCV axes) at ``eye`` looking at ``target``."""
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)  # y down: x = down x forward would flip; this gives x right
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, eye
    return pose


def render(pose: np.ndarray):
    """Depth (H, W) float32 metres and RGB (H, W, 3) uint8 of a sphere before a wall."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    dirs = rays_cam @ pose[:3, :3].T  # world direction per unit camera z
    o = pose[:3, 3]
    t_wall = np.where(dirs[..., 2] > 1e-9, (WALL_Z - o[2]) / np.where(dirs[..., 2] > 1e-9, dirs[..., 2], 1), np.inf)
    oc = o - SPHERE_C
    a = (dirs**2).sum(-1)
    b = 2 * (dirs @ oc)
    c = oc @ oc - SPHERE_R**2
    disc = b * b - 4 * a * c
    t_sph = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
    t_sph = np.where(t_sph > 0, t_sph, np.inf)
    depth = np.minimum(t_wall, t_sph)  # camera z, since dirs have unit camera z
    depth = np.where(np.isfinite(depth), depth, 0).astype(np.float32)
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[..., 0] = np.where(t_sph < t_wall, 200, 40)
    rgb[..., 1] = (u * 3 % 256).astype(np.uint8)
    rgb[..., 2] = (v * 4 % 256).astype(np.uint8)
    return depth, rgb


def make_frames(n: int, seed: int):
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(n):
        eye = np.array([0.0, 0.0, 0.0]) + rng.uniform([-0.6, -0.3, -0.3], [0.6, 0.3, 0.3])
        pose = look_pose(eye, target=SPHERE_C + rng.normal(0, 0.1, 3))
        depth, rgb = render(pose)
        frames.append((depth, rgb, pose))
    return frames


@pytest.fixture(scope="module")
def frames():
    return make_frames(8, seed=0)


def new_volume(**kw) -> TSDFVolume:
    args = dict(voxel_size=0.05, trunc_voxels=3.0, max_depth=3.5, block_size=8, color=True)
    args.update(kw)
    return TSDFVolume(**args)


def fuse(frames, indices, vol=None, weights=None):
    vol = vol or new_volume()
    for i in indices:
        d, c, p = frames[i]
        vol.integrate(d, K, p, weight=1.0 if weights is None else weights[i], color=c)
    return vol


def assert_same_volume(a: TSDFVolume, b: TSDFVolume) -> None:
    ia, ta, wa = a.voxels()
    ib, tb, wb = b.voxels()
    assert a.n_blocks == b.n_blocks
    np.testing.assert_array_equal(ia, ib)
    np.testing.assert_allclose(ta, tb, atol=1e-5, rtol=0)
    np.testing.assert_array_equal(wa, wb)
    sa, sb = a.state_dict(), b.state_dict()
    np.testing.assert_array_equal(sa["block_coords"], sb["block_coords"])
    if a.color:
        np.testing.assert_allclose(a.voxel_colors(), b.voxel_colors(), atol=1e-4)


# ----------------------------------------------------------------------------- exactness


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_deintegrating_a_random_subset_equals_fusing_the_rest(frames, seed):
    rng = np.random.default_rng(seed)
    weights = rng.choice([0.5, 1.0, 2.0], size=len(frames))
    vol = fuse(frames, range(len(frames)), weights=weights)
    removed = rng.choice(len(frames), size=rng.integers(1, len(frames)), replace=False)
    for i in rng.permutation(removed):
        d, c, p = frames[i]
        vol.deintegrate(d, K, p, weight=weights[i], color=c)
    kept = [i for i in range(len(frames)) if i not in set(removed.tolist())]
    assert_same_volume(vol, fuse(frames, kept, weights=weights))


def test_integrate_then_deintegrate_one_frame_is_the_identity(frames):
    vol = fuse(frames, [0, 1, 2])
    before = vol.state_dict()
    d, c, p = frames[5]
    vol.integrate(d, K, p, weight=0.75, color=c)
    assert vol.n_blocks >= before["block_coords"].shape[0]
    vol.deintegrate(d, K, p, weight=0.75, color=c)
    after = vol.state_dict()
    for key in ("block_coords", "tsdf_sum", "weight_sum", "color_sum"):
        np.testing.assert_array_equal(before[key], after[key])


# ----------------------------------------------------------------------------- free-space carving


def test_carving_keeps_integrate_then_deintegrate_the_identity(frames):
    vol = fuse(frames, [0, 1, 2], new_volume(carve_free_space=True))
    before = vol.state_dict()
    d, c, p = frames[5]
    vol.integrate(d, K, p, weight=0.75, color=c)
    assert vol.n_blocks > before["block_coords"].shape[0]
    vol.deintegrate(d, K, p, weight=0.75, color=c)
    after = vol.state_dict()
    for key in ("block_coords", "tsdf_sum", "weight_sum", "color_sum"):
        np.testing.assert_array_equal(before[key], after[key])
    for i in (0, 1, 2):
        vol.deintegrate(frames[i][0], K, frames[i][2], color=frames[i][1])
    assert vol.n_blocks == 0


def test_carving_deintegrating_a_subset_equals_fusing_the_rest(frames):
    vol = fuse(frames, range(len(frames)), new_volume(carve_free_space=True))
    for i in (6, 1, 3):
        d, c, p = frames[i]
        vol.deintegrate(d, K, p, color=c)
    assert_same_volume(vol, fuse(frames, [0, 2, 4, 5, 7], new_volume(carve_free_space=True)))


def test_carving_fills_free_space_and_keeps_the_band(frames):
    d, c, p = frames[0]
    plain = fuse(frames, [0])
    carved = fuse(frames, [0], new_volume(carve_free_space=True))
    ijk_p, tsdf_p, w_p = plain.voxels()
    ijk_c, tsdf_c, w_c = carved.voxels()
    assert carved.n_blocks > 1.3 * plain.n_blocks
    # every voxel the band updated is updated alike with carving
    seen = {tuple(v) for v in ijk_c.tolist()}
    assert all(tuple(v) in seen for v in ijk_p.tolist())
    # halfway between the camera and the sphere: free (+1) with carving, unobserved without
    mid = p[:3, 3] + 0.5 * (SPHERE_C - SPHERE_R * (SPHERE_C - p[:3, 3]) / np.linalg.norm(SPHERE_C - p[:3, 3]) - p[:3, 3])
    assert carved.is_observed(mid[None])[0] and not plain.is_observed(mid[None])[0]
    near = np.argmin(np.linalg.norm(ijk_c * carved.voxel_size - mid, axis=1))
    assert tsdf_c[near] == 1.0


def test_carving_erases_a_surface_that_left():
    """A box seen once, then seen through (gone) by later frames: carving erases it, the band alone keeps it."""
    def wall(box: bool):
        depth, _ = render(look_pose([0.0, 0.0, 0.0]))
        depth = np.full_like(depth, WALL_Z)
        if box:
            depth[20:40, 30:50] = 1.2
        return depth

    pose = look_pose([0.0, 0.0, 0.0])
    box_centre = np.array([[0.0, 0.0, 1.2]])
    for carve, kept in ((False, True), (True, False)):
        vol = new_volume(carve_free_space=carve, color=False)
        vol.integrate(wall(True), K, pose)
        for _ in range(3):
            vol.integrate(wall(False), K, pose)
        mesh = vol.extract_mesh()
        near_box = np.abs(np.asarray(mesh.vertices)[:, 2] - 1.2) < 0.1
        assert bool(near_box.any()) is kept, (carve, int(near_box.sum()))


def test_carving_needs_a_finite_max_depth():
    with pytest.raises(ValueError, match="carve_free_space"):
        TSDFVolume(max_depth=float("inf"), carve_free_space=True)
    with pytest.raises(ValueError, match="carve_free_space"):
        TSDFVolume(carve_free_space="yes")


def test_deintegrating_everything_frees_every_block(frames):
    vol = fuse(frames, range(4))
    assert vol.n_blocks > 0 and vol.voxels()[0].shape[0] > 0
    for i in (2, 0, 3, 1):
        d, c, p = frames[i]
        vol.deintegrate(d, K, p, color=c)
    assert vol.n_blocks == 0
    assert vol.voxels()[0].shape == (0, 3)
    assert len(vol.extract_mesh().faces) == 0


def test_deintegrating_a_frame_never_integrated_fails_and_changes_nothing(frames):
    vol = fuse(frames, [0])
    before = vol.state_dict()
    d, c, p = frames[0]
    moved = p.copy()
    moved[:3, 3] += [0.03, 0.0, 0.0]
    with pytest.raises(ValueError, match="not integrated"):
        vol.deintegrate(d, K, moved, color=c)
    after = vol.state_dict()
    for key in ("block_coords", "tsdf_sum", "weight_sum", "color_sum"):
        np.testing.assert_array_equal(before[key], after[key])


# ----------------------------------------------------------------------------- fusion rule


def reference_dist(vol: TSDFVolume, ijk: np.ndarray, depth, pose):
    """Per voxel: the projective truncated distance of one frame and whether it counts."""
    centres = ijk * vol.voxel_size
    w2c = np.linalg.inv(pose)
    cam = centres @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        px = np.floor(K[0, 0] * cam[:, 0] / z + K[0, 2] + 0.5)
        py = np.floor(K[1, 1] * cam[:, 1] / z + K[1, 2] + 0.5)
    inside = (z > 0) & (px >= 0) & (px < W) & (py >= 0) & (py < H)
    d = np.zeros_like(z)
    d[inside] = depth[py[inside].astype(int), px[inside].astype(int)]
    trunc = vol.trunc
    valid = inside & (d > 0) & (d <= vol.max_depth) & (d - z >= -trunc)
    return np.minimum(1.0, (d - z) / trunc), valid


def test_running_average_matches_the_formula(frames):
    vol = new_volume(color=False)
    (d0, _, p0), (d1, _, p1) = frames[0], frames[3]
    vol.integrate(d0, K, p0, weight=1.0)
    ijk, tsdf, weight = vol.voxels()
    ref0, valid0 = reference_dist(vol, ijk, d0, p0)
    assert valid0.all() and np.all(weight == 1.0)
    np.testing.assert_allclose(tsdf, ref0, atol=1e-3)  # distances are stored in 1/1024 steps
    # every voxel near the surface that the frame sees is allocated (the band is covered)
    surf = vol.voxels()[0][np.abs(tsdf) < 0.99]
    assert surf.shape[0] > 200

    vol.integrate(d1, K, p1, weight=2.0)
    ijk, tsdf, weight = vol.voxels()
    ref0, valid0 = reference_dist(vol, ijk, d0, p0)
    ref1, valid1 = reference_dist(vol, ijk, d1, p1)
    both = weight == 3.0
    assert both.sum() > 100
    assert np.all(valid0[both] & valid1[both])
    np.testing.assert_allclose(tsdf[both], (ref0[both] + 2 * ref1[both]) / 3, atol=1e-3)
    # positive in front of the surface, negative behind
    centres = ijk * vol.voxel_size
    dist_to_sphere = np.linalg.norm(centres - SPHERE_C, axis=1) - SPHERE_R
    near = (np.abs(dist_to_sphere) < 0.5 * vol.trunc) & (np.abs(centres[:, 2] - WALL_Z) > 2 * vol.trunc) & both
    assert near.sum() > 20
    assert np.corrcoef(tsdf[near], dist_to_sphere[near])[0, 1] > 0.8


def test_uint16_depth_is_divided_by_depth_scale(frames):
    d, _, p = frames[0]
    a = new_volume(color=False)
    a.integrate(d, K, p)
    b = new_volume(color=False, depth_scale=1000.0)
    b.integrate(np.round(d * 1000).astype(np.uint16), K, p)
    ia, ta, _ = a.voxels()
    ib, tb, _ = b.voxels()
    common, xa, xb = np.intersect1d(ia @ [1 << 40, 1 << 20, 1], ib @ [1 << 40, 1 << 20, 1], return_indices=True)
    assert common.size > 0.95 * ia.shape[0]
    np.testing.assert_allclose(ta[xa], tb[xb], atol=0.02)


def test_memory_follows_the_surface():
    """A 12 m wide wall seen head-on at 2 cm: blocks scale with the wall's area, not the view volume."""
    vol = TSDFVolume(voxel_size=0.02, block_size=8, max_depth=5.0)
    k = np.array([[300.0, 0, 319.5], [0, 300.0, 239.5], [0, 0, 1]])
    depth = np.full((480, 640), 3.0, np.float32)  # a wall 3 m ahead: 6.4 m x 4.8 m in view
    vol.integrate(depth, k, np.eye(4))
    face = (8 * 0.02) ** 2
    area = (640 / 300 * 3.0) * (480 / 300 * 3.0)
    assert vol.n_blocks <= 3 * area / face
    assert vol.n_blocks >= area / face * 0.9
    assert vol.memory_bytes() < 60e6


# ----------------------------------------------------------------------------- mesh


def test_mesh_lies_on_the_surface_and_avoids_unobserved_space(frames):
    vol = fuse(frames, range(len(frames)))
    mesh = vol.extract_mesh()
    assert len(mesh.faces) > 500
    v = mesh.vertices
    d_sphere = np.abs(np.linalg.norm(v - SPHERE_C, axis=1) - SPHERE_R)
    d_wall = np.abs(v[:, 2] - WALL_Z)
    assert np.median(np.minimum(d_sphere, d_wall)) < 0.3 * vol.voxel_size
    # every vertex sits on a grid edge whose two end voxels are observed
    g = v / vol.voxel_size
    lo, hi = np.floor(g + 1e-6), np.ceil(g - 1e-6)
    assert vol.is_observed(lo * vol.voxel_size).all() and vol.is_observed(hi * vol.voxel_size).all()
    # normals point to the free side: towards the cameras
    on_sphere = d_sphere < vol.voxel_size
    outward = (v[on_sphere] - SPHERE_C) / SPHERE_R
    assert (np.einsum("ij,ij->i", mesh.vertex_normals[on_sphere], outward) > 0).mean() > 0.95
    assert mesh.visual.vertex_colors.shape == (len(v), 4)
    red = mesh.visual.vertex_colors[on_sphere, 0].astype(float)
    assert np.median(red) > 150


def test_mesh_of_an_empty_volume_is_empty():
    mesh = new_volume().extract_mesh()
    assert len(mesh.vertices) == 0 and len(mesh.faces) == 0


# ----------------------------------------------------------------------------- state


def test_copy_state_dict_save_and_load_round_trip(frames, tmp_path):
    vol = fuse(frames, [0, 1])
    twin = vol.copy()
    d, c, p = frames[2]
    twin.integrate(d, K, p, color=c)
    assert twin.n_blocks != vol.n_blocks or not np.array_equal(twin.voxels()[2], vol.voxels()[2])
    restored = new_volume()
    restored.load_state_dict(vol.state_dict())
    assert_same_volume(vol, restored)
    path = tmp_path / "vol.npz"
    vol.save(path)
    loaded = TSDFVolume.load(path)
    assert loaded.params() == vol.params()
    assert_same_volume(vol, loaded)
    # a restored volume keeps de-integrating exactly
    for i in (1, 0):
        d, c, p = frames[i]
        loaded.deintegrate(d, K, p, color=c)
    assert loaded.n_blocks == 0


def test_bad_state_and_files_name_the_field(frames, tmp_path):
    state = fuse(frames, [0]).state_dict()
    broken = dict(state)
    del broken["weight_sum"]
    with pytest.raises(DataFormatError, match="weight_sum"):
        new_volume().load_state_dict(broken)
    broken = dict(state, tsdf_sum=state["tsdf_sum"][:, :3])
    with pytest.raises(DataFormatError, match="tsdf_sum"):
        new_volume().load_state_dict(broken)
    bad = tmp_path / "not_a_volume.npz"
    bad.write_text("hello")
    with pytest.raises(DataFormatError, match="not_a_volume.npz"):
        TSDFVolume.load(bad)


def test_bad_inputs_say_what_was_expected(frames):
    vol = new_volume()
    d, c, p = frames[0]
    with pytest.raises(ValueError, match="depth"):
        vol.integrate(d[None], K, p)
    with pytest.raises(ValueError, match="intrinsics"):
        vol.integrate(d, np.eye(4), p)
    bad = p.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="pose"):
        vol.integrate(d, K, bad)
    with pytest.raises(ValueError, match="pose"):
        vol.integrate(d, K, p[:3])
    with pytest.raises(ValueError, match="weight"):
        vol.integrate(d, K, p, weight=-1.0)
    with pytest.raises(ValueError, match="color"):
        vol.integrate(d, K, p, color=c[:10])
    with pytest.raises(ValueError, match="color=True"):
        vol.integrate(d, K, p)
    with pytest.raises(ValueError, match="voxel_size"):
        TSDFVolume(voxel_size=0.0)
    with pytest.raises(ValueError, match="block_size"):
        TSDFVolume(block_size=3.5)
    assert vol.n_blocks == 0


def test_weight_overflow_is_refused_and_changes_nothing():
    from livepose.core.tsdf import _kernels

    vol = TSDFVolume(voxel_size=0.05, block_size=4)
    depth = np.full((6, 6), 1.0, np.float32)
    k = np.array([[5.0, 0, 2.5], [0, 5.0, 2.5], [0, 0, 1]])
    per_frame = 1024 * _kernels.WEIGHT_SCALE
    fits = _kernels.MAX_WEIGHT_Q // per_frame
    for _ in range(fits):
        vol.integrate(depth, k, np.eye(4), weight=1024)
    before = vol.state_dict()
    with pytest.raises(ValueError, match="maximum accumulated weight"):
        vol.integrate(depth, k, np.eye(4), weight=1024)
    after = vol.state_dict()
    for key in ("block_coords", "tsdf_sum", "weight_sum"):
        np.testing.assert_array_equal(before[key], after[key])


@pytest.mark.shared
def test_exactness_on_the_hololens_sample(hololens_dir):
    """Real depth: 20 frames fused, 8 of them removed in random order == the other 12 fused."""
    from omegaconf import OmegaConf

    from livepose.core.datasets import open_dataset

    ds = open_dataset(OmegaConf.create({"name": "dvmvs", "root": str(hololens_dir)}))
    frames = [ds.frame(i) for i in range(0, 200, 10)]
    rng = np.random.default_rng(7)
    removed = set(rng.choice(len(frames), size=8, replace=False).tolist())

    def fused(indices):
        vol = TSDFVolume(voxel_size=0.04, trunc_voxels=3, max_depth=3.0, color=True)
        for i in indices:
            f = frames[i]
            vol.integrate(f.depth, f.intrinsics, f.gt_pose, color=f.image)
        return vol

    vol = fused(range(len(frames)))
    for i in rng.permutation(sorted(removed)).tolist():
        f = frames[i]
        vol.deintegrate(f.depth, f.intrinsics, f.gt_pose, color=f.image)
    rest = fused([i for i in range(len(frames)) if i not in removed])
    assert rest.n_blocks > 100
    assert_same_volume(vol, rest)
    a, b = vol.state_dict(), rest.state_dict()
    for key in ("tsdf_sum", "weight_sum", "color_sum"):
        np.testing.assert_array_equal(a[key], b[key])
    assert len(vol.extract_mesh().faces) > 1000


def test_threaded_and_single_threaded_updates_agree(frames, monkeypatch):
    from livepose.core.tsdf import volume as volume_module

    monkeypatch.setattr(volume_module, "_N_THREADS", 3)
    threaded = fuse(frames, range(4))
    monkeypatch.setattr(volume_module, "_N_THREADS", 1)
    single = fuse(frames, range(4))
    a, b = threaded.state_dict(), single.state_dict()
    assert a["block_coords"].shape[0] > 2 * volume_module._CHUNK_BLOCKS  # several chunks were claimed
    for key in ("block_coords", "tsdf_sum", "weight_sum", "color_sum"):
        np.testing.assert_array_equal(a[key], b[key])


# ----------------------------------------------------------------------------- incremental meshes


def assert_same_mesh(a, b) -> None:
    """Array-for-array equality: same vertices, faces and colours in the same order."""
    np.testing.assert_array_equal(np.asarray(a.vertices), np.asarray(b.vertices))
    np.testing.assert_array_equal(np.asarray(a.faces), np.asarray(b.faces))
    ca, cb = a.visual.vertex_colors, b.visual.vertex_colors
    np.testing.assert_array_equal(np.asarray(ca), np.asarray(cb))


@pytest.mark.parametrize("color,block_size", [(True, 2), (False, 8)])
@pytest.mark.parametrize("seed", [4, 5])
def test_incremental_mesh_equals_a_from_scratch_extraction(frames, seed, color, block_size):
    """Random integrate / deintegrate sequences, meshing in between: the cached, incremental
    mesh is identical to meshing every chunk again and to the mesh of a volume fused from
    scratch with the frames left (in another order)."""
    from livepose.core.tsdf.mesh import extract_mesh

    rng = np.random.default_rng(seed)
    vol = new_volume(color=color, block_size=block_size)
    inside: list[int] = []
    partial_seen = False
    for step in range(10):
        out = [i for i in range(len(frames)) if i not in inside]
        for _ in range(int(rng.integers(1, 3))):
            if inside and (not out or rng.random() < 0.4):
                i = inside.pop(int(rng.integers(len(inside))))
                d, c, p = frames[i]
                vol.deintegrate(d, K, p, color=c if color else None)
            elif out:
                i = out.pop(int(rng.integers(len(out))))
                d, c, p = frames[i]
                vol.integrate(d, K, p, color=c if color else None)
                inside.append(i)
        mesh = vol.extract_mesh()
        stats = vol.last_mesh_stats
        partial_seen |= 0 < stats["n_meshed"] < stats["n_chunks"]
        assert_same_mesh(mesh, extract_mesh(vol, incremental=False))
        scratch = new_volume(color=color, block_size=block_size)
        for i in sorted(inside, reverse=True):
            d, c, p = frames[i]
            scratch.integrate(d, K, p, color=c if color else None)
        assert_same_mesh(mesh, scratch.extract_mesh())
    if block_size == 2:  # 40 cm chunks: frames touch only some of them
        assert partial_seen  # some extraction really re-meshed only part of the chunks


def test_incremental_mesh_after_copy_load_and_no_change(frames):
    vol = fuse(frames, [0, 1, 2])
    first = vol.extract_mesh()
    again = vol.extract_mesh()
    assert vol.last_mesh_stats["n_meshed"] == 0  # nothing changed: every piece comes from the cache
    assert_same_mesh(first, again)
    twin = vol.copy()
    d, c, p = frames[3]
    vol.integrate(d, K, p, color=c)
    assert_same_mesh(twin.extract_mesh(), first)  # the copy's cache is not the original's
    twin.load_state_dict(vol.state_dict())
    assert_same_mesh(twin.extract_mesh(), vol.extract_mesh())
    vol.deintegrate(d, K, p, color=c)
    assert_same_mesh(vol.extract_mesh(), first)
    for i in (0, 1, 2):
        d, c, p = frames[i]
        vol.deintegrate(d, K, p, color=c)
    assert len(vol.extract_mesh().faces) == 0


def _trimesh_merged(vertices, faces):
    import trimesh

    m = trimesh.Trimesh(vertices, faces, process=False)
    m.merge_vertices()
    return np.asarray(m.vertices), np.asarray(m.faces)


@pytest.mark.parametrize("collide", [False, True])
def test_vertex_merge_is_trimeshs(frames, monkeypatch, collide):
    """merge_duplicate_vertices keeps exactly the vertices and faces trimesh's merge_vertices
    leaves: on the unmerged chunk pieces of a real volume and on random points with exact
    duplicates, near duplicates (below and above the merge tolerance) and unreferenced
    vertices; with every hash colliding it falls back to trimesh's grouping."""
    from livepose.core.tsdf import mesh as mesh_mod

    if collide:
        monkeypatch.setattr(mesh_mod, "splitmix64", lambda x: np.zeros_like(x))
    vol = fuse(frames, [0, 3, 5], new_volume(block_size=4))
    vol.extract_mesh()
    pieces = [p for p in vol._mesh_cache.values() if p is not None]
    offsets = np.cumsum([0] + [len(p[0]) for p in pieces])
    v = np.concatenate([p[0] for p in pieces]) * vol.voxel_size
    f = np.concatenate([p[1] + o for p, o in zip(pieces, offsets)])
    rng = np.random.default_rng(0)
    r = rng.uniform(-3, 3, (300, 3))
    r = np.concatenate([r, r[:50], r[50:80] + 3e-10, r[80:90] + 1e-6, rng.uniform(-3, 3, (20, 3))])
    rf = rng.integers(0, len(r) - 20, (400, 3))  # the last 20 vertices stay unreferenced
    for verts, faces in ((v, f), (r, rf)):
        mask, inverse = mesh_mod.merge_duplicate_vertices(verts, faces)
        ref_v, ref_f = _trimesh_merged(verts, faces)
        assert len(mask) < len(verts)  # there were duplicates to merge
        np.testing.assert_array_equal(verts[mask], ref_v)
        np.testing.assert_array_equal(inverse[faces], ref_f)


@pytest.mark.parametrize("color,carve", [(True, False), (False, False), (False, True)])
def test_replace_depth_is_deintegrate_then_integrate_and_remeshes_only_changes(frames, color, carve):
    from livepose.core.tsdf.mesh import extract_mesh

    vol = fuse(frames, [0, 1, 2], new_volume(block_size=2, color=color, carve_free_space=carve))
    ref = vol.copy()
    vol.extract_mesh()
    d, c, p = frames[1]
    d2 = d.copy()
    d2[10:20, 50:70] *= 0.9  # a patch moved closer
    d2[40:, :10] = 0  # a patch lost
    c2 = c.copy()
    c2[10:20, 50:70] = 7
    cols = dict(old_color=c, new_color=c2) if color else {}
    vol.replace_depth(d, d2, K, p, **cols)
    ref.deintegrate(d, K, p, color=c if color else None)
    ref.integrate(d2, K, p, color=c2 if color else None)
    assert_same_volume(vol, ref)
    mesh = vol.extract_mesh()
    assert 0 < vol.last_mesh_stats["n_meshed"] < vol.last_mesh_stats["n_chunks"]
    assert_same_mesh(mesh, extract_mesh(vol, incremental=False))
    assert_same_mesh(mesh, ref.extract_mesh())
    vol.replace_depth(d2, d2, K, p, **({"old_color": c2, "new_color": c2} if color else {}))
    assert vol.last_mesh_stats is not None and len(vol._take_dirty_keys()) == 0  # nothing changed
    before = vol.copy()
    with pytest.raises(ValueError, match="was not integrated"):
        vol.replace_depth(frames[5][0], d, K, frames[5][2], **cols)
    assert_same_volume(vol, before)  # a refused swap leaves the volume as it was


@pytest.mark.parametrize("seed", range(4))
def test_replace_depth_equals_the_two_updates_for_random_edits(frames, seed):
    """The one-pass swap against deintegrate + integrate, for edits of every kind: a patch
    moved, lost, appeared, pushed past max_depth, all of the map, or one pixel."""
    rng = np.random.default_rng(seed)
    vol = fuse(frames, [0, 2, 3], new_volume(block_size=4, color=False))
    ref = vol.copy()
    d, _, p = frames[2]
    cur = d
    for _ in range(6):
        nxt = cur.copy()
        kind = rng.integers(0, 6)
        r0, c0 = rng.integers(0, nxt.shape[0] - 8), rng.integers(0, nxt.shape[1] - 8)
        patch = (slice(r0, r0 + rng.integers(1, 30)), slice(c0, c0 + rng.integers(1, 30)))
        if kind == 0:
            nxt[patch] *= rng.uniform(0.8, 1.2)
        elif kind == 1:
            nxt[patch] = 0
        elif kind == 2:
            nxt[patch] = rng.uniform(0.5, 2.5)
        elif kind == 3:
            nxt[patch] = 10.0  # beyond max_depth: invalid
        elif kind == 4:
            nxt = nxt * np.float32(1.01)
        else:
            nxt[r0, c0] += np.float32(0.05)
        vol.replace_depth(cur, nxt, K, p)
        ref.deintegrate(cur, K, p)
        ref.integrate(nxt, K, p)
        assert_same_volume(vol, ref)
        cur = nxt


def test_a_one_row_colour_frame_is_fused_with_its_colours_and_replaced_exactly(frames):
    """A (1, W) frame of a colour volume: integrate averages its colours (it once took the
    one-row image for the no-colour placeholder and left every voxel black), and
    replace_depth leaves what deintegrate + integrate leave."""
    d, c, p = frames[0]
    row = 30
    d1, c1 = d[row:row + 1].copy(), c[row:row + 1].copy()
    k1 = K.copy()
    k1[1, 2] -= row  # the same rays as row 30 of the full frame
    vol = new_volume(block_size=4)
    vol.integrate(d1, k1, p, color=c1)
    assert vol.n_blocks > 0 and vol.voxel_colors().max() > 0
    ref = vol.copy()
    d2 = d1.copy()
    d2[0, 10:30] *= 0.9
    c2 = c1.copy()
    c2[0, 40:50] = 7
    vol.replace_depth(d1, d2, k1, p, old_color=c1, new_color=c2)
    ref.deintegrate(d1, k1, p, color=c1)
    ref.integrate(d2, k1, p, color=c2)
    assert_same_volume(vol, ref)


def _sums_by_key(vol: TSDFVolume):
    keys, slots = vol._sorted_slots()
    colors = vol._color_sum[slots] if vol._color_sum is not None else None
    return keys, vol._tsdf_sum[slots], vol._weight_sum[slots], colors


@pytest.mark.parametrize("color,carve", [(True, False), (False, False), (False, True)])
@pytest.mark.parametrize("seed", [0, 1])
def test_move_frame_is_deintegrate_then_integrate_sum_for_sum(frames, color, carve, seed):
    """The one-pass move (a camera at a corrected pose, or another map and camera) leaves
    the very sums, weights, colours and blocks that deintegrate + integrate leave: small and
    large pose changes, another frame's map, a lost patch, another image size; and the
    blocks it returns are those integrate returns."""
    rng = np.random.default_rng(seed)
    vol = fuse(frames, [0, 2, 3], new_volume(block_size=4, color=color, carve_free_space=carve)) if color else \
        new_volume(block_size=4, color=False, carve_free_space=carve)
    if not color:
        for i in (0, 2, 3):
            vol.integrate(frames[i][0], K, frames[i][2])
    ref = vol.copy()
    d, c, p = frames[2]
    cur = (d, K, p, c)
    for step in range(5):
        shift = np.eye(4)
        shift[:3, 3] = rng.normal(0.0, [0.002, 0.05, 0.3, 0.02, 0.01][step], 3)
        d2, c2, p2 = frames[[2, 2, 5, 2, 6][step]]
        d2 = d2.copy()
        if step == 3:
            d2[5:25, 10:40] = 0  # a lost patch
        k2 = K
        if step == 4:  # another image size and camera
            d2, c2 = d2[::2, ::2].copy(), c2[::2, ::2].copy()
            k2 = K * np.array([[0.5], [0.5], [1.0]])
        new = (d2, k2, shift @ p2, c2)
        cols_old = dict(old_color=cur[3]) if color else {}
        cols_new = dict(new_color=new[3]) if color else {}
        blocks = vol.move_frame(cur[0], cur[1], cur[2], new[0], new[1], new[2], **cols_old, **cols_new)
        ref.deintegrate(cur[0], cur[1], cur[2], color=cur[3] if color else None)
        want = ref.integrate(new[0], new[1], new[2], color=new[3] if color else None)
        np.testing.assert_array_equal(blocks, want)
        for a, b in zip(_sums_by_key(vol), _sums_by_key(ref)):
            if a is None:
                assert b is None
            else:
                np.testing.assert_array_equal(a, b)
        cur = new
    mesh_a, mesh_b = vol.extract_mesh(), ref.extract_mesh()
    np.testing.assert_array_equal(mesh_a.vertices, mesh_b.vertices)
    np.testing.assert_array_equal(mesh_a.faces, mesh_b.faces)


def test_a_refused_move_leaves_the_volume_unchanged(frames):
    """Moving a frame that was never fused (a wrong old pose) raises, like deintegrate, and
    changes no sum and no block."""
    vol = fuse(frames, [0, 1], new_volume(block_size=4))
    before = _sums_by_key(vol)
    d, c, p = frames[3]
    with pytest.raises(ValueError, match="move_frame: the old frame"):
        vol.move_frame(d, K, p, d, K, p, old_color=c, new_color=c)
    for a, b in zip(_sums_by_key(vol), before):
        np.testing.assert_array_equal(a, b)
    d0, c0, p0 = frames[0]
    with pytest.raises(ValueError, match="blocks: expected the sorted unique"):  # a block list that integrate() cannot have returned
        vol.move_frame(d0, K, p0, d0, K, p0, old_color=c0, new_color=c0, old_blocks=np.zeros((2, 2)))


@pytest.mark.parametrize("bad", ["duplicate", "unsorted", "negative"])
def test_a_block_list_integrate_cannot_have_returned_is_refused_and_changes_nothing(frames, bad):
    """``blocks=`` / ``old_blocks=`` must be what integrate returned (sorted, unique, >= 0):
    a repeated key once fused a block twice and crashed half-way (KeyError, a slot leaked),
    an unsorted list made move_frame's merge give blocks wrong roles (silently wrong sums)."""
    d0, c0, p0 = frames[0]
    d1, c1, p1 = frames[1]
    vol = new_volume(block_size=4)
    blocks = vol.integrate(d0, K, p0, color=c0)
    wrong = {"duplicate": np.sort(np.r_[blocks, blocks[:5]]), "unsorted": blocks[::-1].copy(),
             "negative": np.r_[-5, blocks]}[bad]
    before = _sums_by_key(vol)
    calls = [
        lambda: vol.integrate(d0, K, p0, color=c0, blocks=wrong),
        lambda: vol.deintegrate(d0, K, p0, color=c0, blocks=wrong),
        lambda: vol.replace_depth(d0, d0 * np.float32(0.9), K, p0, old_color=c0, new_color=c0, old_blocks=wrong),
        lambda: vol.move_frame(d0, K, p0, d1, K, p1, old_color=c0, new_color=c1, old_blocks=wrong),
    ]
    for call in calls:
        with pytest.raises(ValueError, match="blocks: expected the sorted unique"):
            call()
        for a, b in zip(_sums_by_key(vol), before):
            np.testing.assert_array_equal(a, b)


def test_the_block_lists_handed_out_and_taken_back_cannot_alter_the_incremental_mesh(frames):
    """The keys integrate / move_frame / replace_depth return were the very array the volume
    kept as "touched since the last mesh": a caller writing into it (or into a list it passed
    as blocks=) made the next incremental mesh skip changed chunks. They are read-only now,
    and a caller's list is copied."""
    from livepose.core.tsdf.mesh import extract_mesh

    (d0, c0, p0), (d1, c1, p1), (d2, c2, p2) = frames[0], frames[1], frames[2]
    vol = new_volume(block_size=4)
    mine = vol.integrate(d0, K, p0, color=c0).copy()  # a writable list of the caller's
    vol.extract_mesh()
    handed = [vol.integrate(d1, K, p1, color=c1)]
    vol.deintegrate(d0, K, p0, color=c0, blocks=mine)
    mine[:] = mine[0]
    handed.append(vol.move_frame(d1, K, p1, d2, K, p2, old_color=c1, new_color=c2, old_blocks=handed[0]))
    handed.append(vol.replace_depth(d2, d2 * np.float32(0.95), K, p2, old_color=c2, new_color=c2, old_blocks=handed[1]))
    for keys in handed:
        with pytest.raises(ValueError, match="read-only"):
            keys[:] = keys[0]
    assert_same_mesh(vol.extract_mesh(), extract_mesh(vol, incremental=False))
