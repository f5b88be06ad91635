"""Trimming: geometry outside every camera frustum (or hidden from every camera) is not scored."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from eval_scene import K, SceneDataset, render, room_mesh, trajectory
from livepose.core.evaluation.live_gt import LiveGroundTruth
from livepose.core.evaluation.metrics import mesh_metrics
from livepose.core.evaluation.trim import MeshTrimmer, camera_rays, render_depths, scaled_camera


def _box(centre, size=0.5):
    b = trimesh.creation.box(extents=(size, size, size))
    b.apply_translation(centre)
    return b


def _dense(mesh, edge=0.05):
    """Subdivided so that its vertices sample its surface (the metrics score vertices)."""
    return trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=edge))


def _cameras(trimmer, poses, hw=(48, 64)):
    return trimmer.cameras([K] * len(poses), poses, [hw] * len(poses))


def test_rendered_depth_is_z_depth():
    # a wall 2 m in front of the camera: every pixel reads 2.0 (z-depth, not ray length)
    wall = trimesh.Trimesh(vertices=[[-5, -5, 2], [5, -5, 2], [5, 5, 2], [-5, 5, 2]], faces=[[0, 1, 2], [0, 2, 3]])
    depth = render(wall, np.eye(4))
    assert depth.shape == (48, 64) and np.allclose(depth, 2.0, atol=1e-5)
    rays = camera_rays(K, np.eye(4), (48, 64))
    assert rays.shape == (48 * 64, 6) and np.allclose(rays[:, 5], 1.0)
    assert render_depths(trimesh.Trimesh(), [(K, np.eye(4), (4, 5))])[0].shape == (4, 5)  # empty mesh: no hit


def test_scaled_camera_keeps_pixel_centres_aligned():
    Ks, hw = scaled_camera(K, (48, 64), 0.5)
    assert hw == (24, 32)
    assert Ks[0, 0] == pytest.approx(25.0) and Ks[0, 2] == pytest.approx((31.5 + 0.5) * 0.5 - 0.5)


def test_geometry_outside_every_frustum_is_not_scored():
    ds = SceneDataset(12)
    poses = ds.gt_poses
    gt = LiveGroundTruth(ds, stride=1)
    gt.update(11, poses)
    room = _dense(room_mesh())
    # every camera stands at z=-0.5 looking towards +z (yaw within +-0.6 rad, 65 deg FOV):
    # a box at z=-1.6 is behind all of them
    behind = _dense(_box((0.0, 0.3, -1.6)))
    for P in poses:
        cam = (np.linalg.inv(P) @ np.append(behind.centroid, 1.0))[:3]
        assert cam[2] < 0  # behind the camera
    pred = trimesh.util.concatenate([room, behind])
    trimmer = MeshTrimmer(scale=1.0)
    trimmed = trimmer.trim(pred, _cameras(trimmer, poses))
    assert len(trimmed.faces) > 1000
    near_box = np.all(np.abs(trimmed.vertices - behind.centroid) < 0.35, axis=1)
    assert not near_box.any()
    raw = mesh_metrics(pred, gt.mesh())
    cut = mesh_metrics(trimmed, gt.mesh())
    # untrimmed, the box and the walls no camera saw count as wrong
    assert raw["prec"] < 0.5 and cut["prec"] > 0.99 and cut["fscore"] > 0.99
    # the room without the box trims to exactly the same surface: the box added nothing
    alone = mesh_metrics(trimmer.trim(room, _cameras(trimmer, poses)), trimmed, downsample=0)
    assert alone["chamfer"] < 1e-6


def test_hidden_geometry_behind_a_wall_is_not_scored_and_reduced_resolution_agrees():
    ds = SceneDataset(12)
    poses = ds.gt_poses
    outside = _box((0.0, 0.0, 2.6))  # beyond the far wall at z=2, in the frustums but occluded
    pred = trimesh.util.concatenate([room_mesh(), outside])
    full = MeshTrimmer(scale=1.0)
    quarter = MeshTrimmer(scale=0.5)
    a = full.trim(pred, _cameras(full, poses))
    b = quarter.trim(pred, _cameras(quarter, poses))
    for trimmed in (a, b):
        assert not (trimmed.vertices[:, 2] > 2.1).any()
    m = mesh_metrics(b, a)
    assert m["fscore"] > 0.95  # half resolution loses next to nothing at 4 cm voxels
    assert set(quarter.last_timing) == {"render_ms", "fuse_ms", "mesh_ms", "total_ms"}


def test_an_empty_prediction_trims_to_empty():
    trimmer = MeshTrimmer()
    out = trimmer.trim(trimesh.Trimesh(), _cameras(trimmer, trajectory(3)))
    assert len(out.vertices) == 0


def test_bad_scale_is_rejected():
    with pytest.raises(ValueError, match="scale"):
        MeshTrimmer(scale=0)


def test_incremental_trim_equals_trimming_from_scratch_at_every_step():
    poses = trajectory(8)
    room = room_mesh()
    box = _box((0.8, 0.9, 1.0), 0.6)
    inc, ref = MeshTrimmer(scale=0.5), MeshTrimmer(scale=0.5)
    steps = [
        (room, range(0, 4), {}),  # first views
        (trimesh.util.concatenate([room, box]), range(0, 6), {}),  # the mesh grows, two new views
        (trimesh.util.concatenate([room, box]), range(0, 6), {}),  # nothing changed: nothing re-fused
        (trimesh.util.concatenate([room, _box((0.5, 0.9, 1.2), 0.6)]), range(0, 8), {2: 0.05}),  # box moved, a pose corrected
        (room, [0, 1, 3, 4, 5, 6, 7], {}),  # a view lost, the box gone
    ]
    for n, (mesh, keys, shifts) in enumerate(steps):
        P = poses.copy()
        for k, dx in shifts.items():
            P[k, 0, 3] += dx
        keys = list(keys)
        cams = _cameras(inc, P[keys])
        got = inc.update(mesh, dict(zip(keys, cams)))
        want = ref.trim(mesh, cams)
        assert np.array_equal(got.faces, want.faces) and np.allclose(got.vertices, want.vertices, atol=1e-6)
        if n == 2:
            assert inc.last_timing["n_refused"] == 0 and inc.last_timing["n_rendered"] == 0
        if n == 4:
            assert inc.last_timing["n_refused"] >= 1
    a = inc._volume.voxels()
    fresh = MeshTrimmer(scale=0.5)
    fresh.update(room, dict(zip([0, 1, 3, 4, 5, 6, 7], _cameras(fresh, poses[[0, 1, 3, 4, 5, 6, 7]]))))
    b = fresh._volume.voxels()
    assert all(np.array_equal(x, y) for x, y in zip(a, b))  # exactly the same volume


def test_views_that_cannot_see_a_change_are_not_rendered_again():
    from livepose.core.evaluation.trim import changed_boxes, view_sees_boxes

    room = room_mesh()
    far = _box((1.6, 0.9, -1.8), 0.3)  # behind every camera of the trajectory
    poses = trajectory(6)
    trimmer = MeshTrimmer(scale=0.5)
    views = dict(enumerate(_cameras(trimmer, poses)))
    trimmer.update(room, views)
    assert trimmer.last_timing["n_rendered"] == 6
    both = trimesh.util.concatenate([room, far])
    boxes = changed_boxes(room, both)
    assert len(boxes) >= 1 and np.all(boxes[:, 0] >= far.bounds[0] - 1e-6) and np.all(boxes[:, 1] <= far.bounds[1] + 1e-6)
    assert not any(view_sees_boxes(K, P, hw, boxes, 3.0) for K, P, hw in views.values())
    got = trimmer.update(both, views)
    assert trimmer.last_timing["n_rendered"] == 0
    assert np.array_equal(got.faces, MeshTrimmer(scale=0.5).trim(both, list(views.values())).faces)
    # a box in front of the cameras is seen: those views are rendered again
    front = trimesh.util.concatenate([room, _box((0.0, 0.5, 1.0), 0.3)])
    trimmer.update(front, views)
    assert trimmer.last_timing["n_rendered"] >= 1
    assert not view_sees_boxes(K, np.eye(4), (48, 64), np.array([[[0, 0, 3.5], [0.1, 0.1, 3.6]]]), 3.0)  # beyond max depth
    assert view_sees_boxes(K, np.eye(4), (48, 64), np.array([[[0, 0, 1.5], [0.1, 0.1, 1.6]]]), 3.0)


def test_only_pixels_that_may_see_a_change_are_cast_again():
    """pixels_seeing_boxes is conservative: outside its pixels, the renders of the mesh before
    and after a change agree exactly; the incremental trimmer (which casts only those rays)
    still gives the from-scratch result."""
    from livepose.core.evaluation.trim import changed_boxes, pixels_seeing_boxes

    room = room_mesh()
    poses = trajectory(6)
    trimmer = MeshTrimmer(scale=0.5)
    cams = _cameras(trimmer, poses)
    before = trimesh.util.concatenate([room, _box((0.3, 0.6, 1.4), 0.2)])
    after = trimesh.util.concatenate([room, _box((0.35, 0.6, 1.4), 0.2)])
    boxes = changed_boxes(before, after)
    partial = 0
    for (K_, P, hw), d0, d1 in zip(cams, render_depths(before, cams), render_depths(after, cams)):
        pix = pixels_seeing_boxes(K_, P, hw, boxes, 3.0)
        assert pix is None or len(pix) < hw[0] * hw[1]
        keep = np.ones(hw[0] * hw[1], dtype=bool)
        if pix is not None:
            keep[pix] = False
            partial += 0 < len(pix)
        assert np.array_equal(d0.reshape(-1)[keep], d1.reshape(-1)[keep])
    assert partial >= 1  # some view re-cast only part of its rays
    views = dict(enumerate(cams))
    trimmer.update(before, views)
    got = trimmer.update(after, views)
    want = MeshTrimmer(scale=0.5).trim(after, cams)
    assert np.array_equal(got.faces, want.faces) and np.array_equal(got.vertices, want.vertices)
    behind = np.array([[[-0.1, -0.1, -0.05], [0.1, 0.1, 0.5]]])  # reaches behind the camera plane
    assert pixels_seeing_boxes(K, np.eye(4), (48, 64), behind, 3.0) is None
    assert len(pixels_seeing_boxes(K, np.eye(4), (48, 64), np.array([[[0, 0, 3.5], [0.1, 0.1, 3.6]]]), 3.0)) == 0


def test_cull_views_is_the_one_view_functions_batched():
    """cull_views gives, for every view, what view_sees_boxes + pixels_seeing_boxes give one by one
    (boxes in front, beyond max_depth, behind the camera, out of the frustum; two image sizes)."""
    from livepose.core.evaluation.trim import cull_views, pixels_seeing_boxes, view_sees_boxes

    rng = np.random.default_rng(3)
    poses = trajectory(12)
    Ks = [K, K * np.array([[0.5], [0.5], [1.0]])]
    cams = [(Ks[i % 2], P, (48, 64) if i % 2 == 0 else (24, 32)) for i, P in enumerate(poses)]
    lo = rng.uniform(-1.5, 2.5, size=(40, 3))
    boxes = np.stack([lo, lo + rng.uniform(0.02, 0.6, size=(40, 3))], axis=1)
    small = np.stack([lo, lo + 0.05], axis=1)[:3]  # three small boxes: the last view sees none
    for sel in (boxes, small, boxes[:1], boxes[:0], np.array([[[-0.1, -0.1, -0.05], [0.1, 0.1, 0.5]]])):
        got = cull_views(cams, sel, 3.0)
        kinds = set()
        for (K_, P, hw), g in zip(cams, got):
            want = pixels_seeing_boxes(K_, P, hw, sel, 3.0) if view_sees_boxes(K_, P, hw, sel, 3.0) else np.zeros(0, np.int64)
            if want is None:
                assert g is None
                kinds.add("all")
            else:
                assert g is not None and np.array_equal(g, want)
                kinds.add("some" if len(want) else "none")
        if len(sel) == 40:
            assert "some" in kinds  # the random boxes exercise partial renders
        if len(sel) == 3:
            assert kinds == {"some", "none"}


def test_rays_of_some_pixels_are_those_rows_of_all_rays():
    """camera_rays(..., pixels) computes only those rays, bit for bit the rows of the full set
    (the partial re-renders rely on it to stay exact)."""
    rng = np.random.default_rng(1)
    for P in trajectory(8):
        full = camera_rays(K, P, (48, 64))
        pix = np.sort(rng.choice(48 * 64, int(rng.integers(1, 48 * 64)), replace=False))
        assert np.array_equal(camera_rays(K, P, (48, 64), pix), full[pix])


def test_changed_boxes_refuses_keys_or_orders_that_do_not_fit_the_meshes():
    """changed_boxes' compiled passes index the faces with the keys' positions and the keys
    with the orders, unchecked (numba does not bounds-check): keys of another mesh, or an
    order with an index outside the keys, once read and wrote outside the arrays; now a
    ValueError names the argument."""
    from livepose.core.evaluation.trim import changed_boxes, triangle_keys

    room = room_mesh()
    grown = trimesh.util.concatenate([room, _box((0.3, 0.6, 1.4), 0.2)])
    kr, kg = triangle_keys(room), triangle_keys(grown)
    with pytest.raises(ValueError, match="old_keys"):
        changed_boxes(room, grown, old_keys=kg, new_keys=kg)  # keys of another (larger) mesh
    with pytest.raises(ValueError, match="new_keys"):
        changed_boxes(room, grown, old_keys=kr, new_keys=kr)
    bad_order = np.argsort(kr)
    bad_order[0] = len(kr) + 10**6
    with pytest.raises(ValueError, match="old_order"):
        changed_boxes(room, grown, old_keys=kr, new_keys=kg, old_order=bad_order)
    with pytest.raises(ValueError, match="new_order"):
        changed_boxes(room, grown, old_keys=kr, new_keys=kg, new_order=np.argsort(kg)[:-1])
    faces = np.asarray(grown.faces).copy()
    faces[3, 1] = len(grown.vertices) + 7
    broken = trimesh.Trimesh(np.asarray(grown.vertices), faces, process=False, validate=False)
    with pytest.raises(ValueError, match="vertices"):
        changed_boxes(room, broken, old_keys=kr, new_keys=kg)
    np.testing.assert_array_equal(changed_boxes(room, grown, old_keys=kr, new_keys=kg, old_order=np.argsort(kr),
                                                new_order=np.argsort(kg)), changed_boxes(room, grown))


def test_a_mesh_changed_in_place_between_updates_is_trimmed_as_from_scratch():
    """A method may return the same mesh object, edited in place: the trimmer kept that object
    as "the last mesh", so the triangles that left were looked up at their new positions, the
    views that saw only where they had been were not rendered again, and the trim differed
    from the from-scratch one. It keeps a copy now."""
    box = _box((0.3, 0.6, 1.4), 0.3)
    mesh = trimesh.util.concatenate([room_mesh(), box])
    trimmer = MeshTrimmer(scale=0.5)
    views = dict(enumerate(_cameras(trimmer, trajectory(6))))
    trimmer.update(mesh, views)
    vertices = mesh.vertices.copy()
    vertices[-len(box.vertices):, 0] += 0.6  # the box moves sideways, in the same object
    mesh.vertices = vertices
    got = trimmer.update(mesh, views)
    want = MeshTrimmer(scale=0.5).trim(mesh, list(views.values()))
    assert np.array_equal(got.faces, want.faces) and np.array_equal(got.vertices, want.vertices)


def test_a_move_below_float32_resolution_is_a_change_for_the_incremental_trim():
    """The renderer works on the float64 corners, but triangles were compared by a hash of their
    float32 corners: a float64 mesh whose vertices moved by less than float32 resolution kept
    its triangle keys, so views (or pixels) that saw only such triangles were not rendered
    again and the incremental trim differed from the from-scratch one."""
    from livepose.core.evaluation.trim import triangle_keys

    room = _dense(room_mesh(), 0.1)
    v = np.asarray(room.vertices).astype(np.float32).astype(np.float64)
    ulp = np.spacing(np.abs(v).astype(np.float32)).astype(np.float64)
    views = None
    for frac in (-0.2, 0.3, 0.45):
        trimmer = MeshTrimmer(scale=0.5)
        views = views or dict(enumerate(_cameras(trimmer, trajectory(6))))
        before = trimesh.Trimesh(v, room.faces, process=False)
        trimmer.update(before, views)
        after = trimesh.Trimesh(np.where(v != 0, v + frac * ulp, v), room.faces, process=False)
        assert not np.array_equal(triangle_keys(before), triangle_keys(after))
        got = trimmer.update(after, views)
        want = MeshTrimmer(scale=0.5).trim(after, list(views.values()))
        assert np.array_equal(got.faces, want.faces) and np.array_equal(got.vertices, want.vertices), frac
