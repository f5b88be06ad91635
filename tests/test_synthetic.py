"""dataset=synthetic: deterministic rooms, exact depth, consistent colour across views, a loop."""

from __future__ import annotations

import numpy as np
import pytest

from livepose.core.datasets import open_dataset
from livepose.core.errors import ConfigError


@pytest.fixture(scope="module")
def room0():
    return open_dataset({"name": "synthetic", "scene": 0, "seed": 0, "n_frames": 400})


def test_frames_and_shapes(room0):
    assert len(room0) == 400 and room0.image_size == (240, 320)
    f = room0[10]
    assert f.image.dtype == np.uint8 and f.image.shape == (240, 320, 3)
    assert f.depth.dtype == np.float32 and f.depth.shape == (240, 320)
    assert (f.depth > 0.2).all() and (f.depth < 6).all()  # closed room: every ray hits
    assert f.image.std() > 10  # textured, not flat
    np.testing.assert_array_equal(f.gt_pose, room0.gt_poses[10])
    R = f.gt_pose[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)


def test_deterministic_and_scenes_differ(room0):
    again = open_dataset({"name": "synthetic", "scene": 0, "seed": 0, "n_frames": 400})
    np.testing.assert_array_equal(again.gt_poses, room0.gt_poses)
    np.testing.assert_array_equal(again[5].image, room0[5].image)
    other = open_dataset({"name": "synthetic", "scene": 1, "n_frames": 400})
    assert not np.allclose(other.room.size, room0.room.size)
    assert not np.allclose(other.gt_poses[:, :3, 3], room0.gt_poses[:, :3, 3])


def _backproject(frame, step=7):
    h, w = frame.depth.shape
    v, u = np.mgrid[0:h:step, 0:w:step]
    z = frame.depth[v, u]
    K = frame.intrinsics
    pts_cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1).reshape(-1, 3)
    P = frame.gt_pose
    return pts_cam @ P[:3, :3].T + P[:3, 3], u.ravel(), v.ravel()


def test_depth_is_exact_on_the_gt_mesh(room0):
    import open3d as o3d

    mesh = room0.gt_mesh()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)), o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    pts, _, _ = _backproject(room0[123])
    dist = scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
    assert np.percentile(dist, 99) < 1e-3  # z-depth, not ray length: points land on the surface


def test_colour_is_consistent_across_views(room0):
    """A surface point has (almost) the same colour in a nearby view: photometric MVS works."""
    a, b = room0[200], room0[204]
    pts, u, v = _backproject(a, step=3)
    P = np.linalg.inv(b.gt_pose)
    cam = pts @ P[:3, :3].T + P[:3, 3]
    K = b.intrinsics
    ub = np.round(K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]).astype(int)
    vb = np.round(K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]).astype(int)
    ok = (ub >= 0) & (ub < 320) & (vb >= 0) & (vb < 240)
    ok[ok] &= np.abs(b.depth[vb[ok], ub[ok]] - cam[ok, 2]) < 0.01  # not occluded
    assert ok.mean() > 0.5
    diff = np.abs(a.image[v[ok], u[ok]].astype(int) - b.image[vb[ok], ub[ok]].astype(int)).mean(axis=1)
    rng = np.random.default_rng(0)
    shuffled = np.abs(a.image[v[ok], u[ok]].astype(int) - b.image[vb[ok], ub[ok]][rng.permutation(ok.sum())].astype(int)).mean(axis=1)
    assert np.median(diff) < 12 and np.median(diff) < 0.4 * np.median(shuffled)


def test_trajectory_is_smooth_and_revisits(room0):
    P = room0.gt_poses
    c = P[:, :3, 3]
    step = np.linalg.norm(np.diff(c, axis=0), axis=1)
    assert step.max() < 0.06 and step.mean() > 0.01  # 30 Hz handheld: 1-6 cm per frame
    # a revisit: some late frame is close to an early one in position and view direction
    early, late = slice(0, 80), slice(300, 400)
    d = np.linalg.norm(c[late][:, None] - c[early][None], axis=2)
    cosang = np.einsum("ik,jk->ij", P[late, :3, 2], P[early, :3, 2])
    assert ((d < 0.3) & (cosang > np.cos(np.deg2rad(25)))).any()
    size = room0.room.size
    assert (c[:, 0] > 0.5).all() and (c[:, 0] < size[0] - 0.5).all()


def test_gt_mesh_is_the_whole_room(room0):
    mesh = room0.gt_mesh()
    lo, hi = mesh.bounds
    np.testing.assert_allclose(lo, [0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(hi, room0.room.size, atol=1e-9)
    assert len(mesh.faces) > 500  # furniture, not only the shell


def test_bad_config():
    with pytest.raises(ConfigError, match="unknown key frames; valid keys: fps, height, hfov_deg, loops, n_frames"):
        open_dataset({"name": "synthetic", "frames": 10})
    with pytest.raises(ConfigError, match="n_frames"):
        open_dataset({"name": "synthetic", "n_frames": 1})
    # zero is a value, not "unset": it is refused, never replaced by the default
    for key, value in (("fps", 0), ("loops", 0), ("hfov_deg", 0), ("hfov_deg", 180), ("height", 0), ("scene", "abc")):
        with pytest.raises(ConfigError, match=f"dataset.{key}: expected"):
            open_dataset({"name": "synthetic", key: value})


def test_resolution_scales(room0):
    small = open_dataset({"name": "synthetic", "height": 60, "width": 80, "n_frames": 400})
    f = small[10]
    assert f.image.shape == (60, 80, 3)
    assert f.intrinsics[0, 0] == pytest.approx(room0[0].intrinsics[0, 0] / 4)
