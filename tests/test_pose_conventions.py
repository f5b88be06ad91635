"""Pose conventions: the conversions, the ``dataset.poses`` override, and the checks that
warn when poses look world-to-camera, OpenGL-axed, upside down or in millimetres."""

from __future__ import annotations

import logging
from types import SimpleNamespace

import numpy as np
import pytest

from capture_fixtures import dataset_arrays, record3d_members, write_colmap, write_dvmvs, write_strayscanner, write_zip
from livepose.core.datasets import open_dataset
from livepose.core.datasets.conventions import (
    OPENGL_FLIP,
    PoseConvention,
    check_dataset,
    check_poses,
    from_livepose,
    parse_pose_override,
    to_livepose,
)
from livepose.core.errors import ConfigError, DataFormatError

N = 16


@pytest.fixture(scope="module")
def scene():
    ds = open_dataset({"name": "synthetic", "n_frames": N, "height": 72, "width": 96, "loops": 0.15})  # ~8 cm a frame
    return dataset_arrays(ds)


@pytest.fixture(scope="module")
def long_path():
    """200 frames of the synthetic room's handheld path (poses only: nothing rendered)."""
    return open_dataset({"name": "synthetic", "n_frames": 200}).gt_poses


def _warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == "livepose.conventions" and r.levelno >= logging.WARNING]


def _rot(axis, deg):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.deg2rad(deg) * np.asarray(axis, float)).as_matrix()


def test_conversions_round_trip_and_mean_what_they_say():
    rng = np.random.default_rng(0)
    P = np.tile(np.eye(4), (5, 1, 1))
    for k in range(5):
        P[k, :3, :3] = _rot(rng.normal(size=3), rng.uniform(0, 170))
        P[k, :3, 3] = rng.normal(size=3)
    for frame in ("c2w", "w2c"):
        for axes in ("opencv", "opengl"):
            conv = PoseConvention(frame, axes)
            np.testing.assert_allclose(to_livepose(from_livepose(P, conv), conv), P, atol=1e-12)
    w2c = from_livepose(P, PoseConvention("w2c", "opencv"))
    np.testing.assert_allclose(w2c @ P, np.tile(np.eye(4), (5, 1, 1)), atol=1e-12)  # really the inverse
    gl = from_livepose(P, PoseConvention("c2w", "opengl"))
    np.testing.assert_allclose(gl[:, :3, 1], -P[:, :3, 1])  # y up instead of down
    np.testing.assert_allclose(gl[:, :3, 2], -P[:, :3, 2])  # z backward instead of forward
    np.testing.assert_allclose(gl[:, :3, 3], P[:, :3, 3])  # same camera centre
    np.testing.assert_allclose(gl, P @ OPENGL_FLIP)


def test_world_to_camera_file_fed_as_camera_to_world_warns(scene, tmp_path, caplog):
    imgs, deps, P, K = scene
    root = write_dvmvs(tmp_path / "w2c", imgs, deps, np.linalg.inv(P), K)
    with caplog.at_level(logging.WARNING, logger="livepose.conventions"):
        ds = open_dataset({"name": "dvmvs", "root": str(root)})
    msgs = _warnings(caplog)
    assert len(msgs) == 1 and "poses look like world-to-camera" in msgs[0] and "dataset.poses.convention=w2c" in msgs[0], msgs
    rep = check_dataset(ds, emit=False)
    assert rep.agreement["world-to-camera"] > 0.5 > 0.2 > rep.agreement["as given"], rep.agreement
    assert f"agrees for {rep.agreement['world-to-camera']:.2f}" in msgs[0]  # the numbers are in the message
    # the override reads the file right, and the warning goes
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="livepose.conventions"):
        fixed = open_dataset({"name": "dvmvs", "root": str(root), "poses": {"convention": "w2c", "axes": None, "scale": None}})
    np.testing.assert_allclose(fixed.gt_poses, P, atol=1e-9)
    np.testing.assert_allclose(fixed[3].gt_pose, P[3], atol=1e-9)
    assert _warnings(caplog) == [] and "poses read as w2c" in fixed.describe()
    # the right file gives no warning
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="livepose.conventions"):
        open_dataset({"name": "dvmvs", "root": str(write_dvmvs(tmp_path / "ok", imgs, deps, P, K))})
    assert _warnings(caplog) == []


def test_millimetre_translations_warn(scene, long_path, tmp_path, caplog):
    imgs, deps, P, K = scene
    mm = P.copy()
    mm[:, :3, 3] *= 1000
    root = write_dvmvs(tmp_path / "mm", imgs, deps, mm, K)
    with caplog.at_level(logging.WARNING, logger="livepose.conventions"):
        open_dataset({"name": "dvmvs", "root": str(root)})
    msgs = _warnings(caplog)
    assert len(msgs) == 1 and "translations look like millimetres" in msgs[0] and "dataset.poses.scale=0.001" in msgs[0], msgs
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="livepose.conventions"):
        fixed = open_dataset({"name": "dvmvs", "root": str(root), "poses": {"scale": 0.001}})
    np.testing.assert_allclose(fixed.gt_poses, P, atol=1e-9)
    assert _warnings(caplog) == []
    # without depth: from the path alone (median step and extent, with the numbers)
    long_mm = long_path.copy()
    long_mm[:, :3, 3] *= 1000
    rep = check_poses(long_mm, "traj.txt", emit=False)
    assert len(rep.warnings) == 1 and "millimetres: the camera moves a median" in rep.warnings[0]
    assert f"{rep.median_step:.1f} units per frame" in rep.warnings[0]
    assert check_poses(long_path, "traj.txt", emit=False).warnings == []


def test_opengl_axes_read_as_opencv_warn_twice(scene, tmp_path, caplog):
    """Record3D read with opencv axes (wrong): depth disagrees and the cameras' up points down."""
    imgs, deps, P, K = scene
    from scipy.spatial.transform import Rotation

    # a y-up world, like ARKit's: turn the z-up synthetic room on its side
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("x", -90, degrees=True).as_matrix()
    Py = T @ P
    root = write_zip(tmp_path / "a.r3d", record3d_members(imgs, deps, Py, K))
    with caplog.at_level(logging.WARNING, logger="livepose.conventions"):
        ds = open_dataset({"name": "record3d", "root": str(root)})
    assert _warnings(caplog) == []
    np.testing.assert_allclose(ds.gt_poses, Py, atol=1e-9)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="livepose.conventions"):
        wrong = open_dataset({"name": "record3d", "root": str(root), "poses": {"axes": "opencv"}})
    np.testing.assert_allclose(wrong.gt_poses, Py @ OPENGL_FLIP, atol=1e-9)
    msgs = _warnings(caplog)
    assert any("poses look like OpenGL axes" in m and "dataset.poses.axes=opengl" in m for m in msgs), msgs
    assert any("the camera y axes look flipped" in m and "world's up [0.0, 1.0, 0.0]" in m for m in msgs), msgs


def test_strayscanner_axes_override_warns(scene, tmp_path, caplog):
    imgs, deps, P, K = scene
    root = write_strayscanner(tmp_path / "s", imgs, deps, P, K)
    with caplog.at_level(logging.WARNING, logger="livepose.conventions"):
        ds = open_dataset({"name": "strayscanner", "root": str(root), "poses": {"axes": "opengl"}})
    np.testing.assert_allclose(ds.gt_poses, P @ OPENGL_FLIP, atol=1e-6)
    assert any("poses look like OpenGL axes" in m for m in _warnings(caplog))


def test_path_check_without_depth(long_path):
    """World-to-camera read as camera-to-world swings the centres with every turn."""
    rep = check_poses(np.linalg.inv(long_path), "colmap:scene", emit=False)
    assert len(rep.warnings) == 1 and "the inverted poses give a smoother, shorter camera-centre path" in rep.warnings[0]
    assert rep.path_length["world-to-camera"] < 0.5 * rep.path_length["as given"]
    assert check_poses(long_path, "colmap:scene", emit=False).warnings == []
    # a camera orbiting the world origin while looking at it: its world-to-camera translation is
    # nearly constant, so the inverted path is short for the right reason: no false alarm
    orbit = []
    for a in np.linspace(0, 2 * np.pi, 120):
        r = 2 + 0.3 * np.sin(a)  # the distance varies: the inverted path is short (1.19 m of 12.6) and no rougher
        c = np.array([r * np.cos(a), r * np.sin(a), 0.3])
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        M = np.eye(4)
        M[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
        M[:3, 3] = c
        orbit.append(M)
    assert check_poses(np.stack(orbit), "orbit", emit=False).warnings == []


def test_colmap_override_and_check(scene, tmp_path, long_path):
    imgs, deps, P, K = scene
    from PIL import Image

    (tmp_path / "src").mkdir()
    paths = []
    for i, im in enumerate(imgs):
        paths.append(tmp_path / "src" / f"{i:03d}.png")
        Image.fromarray(im).save(paths[-1])
    root = write_colmap(tmp_path / "c", paths, P, K, imgs[0].shape[:2])
    misread = open_dataset({"name": "colmap", "root": str(root), "poses": {"convention": "c2w"}}, check_conventions=False)
    np.testing.assert_allclose(misread.gt_poses, np.linalg.inv(P), atol=1e-9)


def test_checks_never_raise_on_odd_input():
    assert check_poses(np.full((4, 4, 4), np.nan), "x", emit=False).warnings == []
    assert check_poses(np.tile(np.eye(4), (2, 1, 1)), "x", emit=False).n_poses == 2
    still = np.tile(np.eye(4), (10, 1, 1))  # a camera that never moves: nothing to judge

    def broken(i):
        raise DataFormatError("depth/00001.png: missing")

    rep = check_poses(still, "x", depth_of=broken, emit=False)
    assert rep.agreement == {} and rep.warnings == []
    assert check_poses(still, "x", depth_of=lambda i: (None, np.eye(3)), emit=False).warnings == []


def test_pose_override_is_validated():
    assert parse_pose_override(None).is_identity
    assert parse_pose_override({"convention": None, "axes": None, "scale": None}).is_identity
    for node, msg in [({"convension": "w2c"}, r"unknown key\(s\) \['convension'\]; valid keys: \['convention', 'axes', 'scale'\]"),
                      ({"convention": "cam2world"}, r"dataset\.poses\.convention: expected one of \['c2w', 'w2c'\]"),
                      ({"axes": "blender"}, r"dataset\.poses\.axes: expected one of \['opencv', 'opengl'\]"),
                      ({"scale": 0}, r"dataset\.poses\.scale: expected a finite number > 0"),
                      ({"scale": float("nan")}, r"dataset\.poses\.scale"), ("w2c", r"expected a mapping")]:
        with pytest.raises(ConfigError, match=msg):
            parse_pose_override(node)


def test_hydra_override_reaches_the_reader(scene, tmp_path):
    from livepose.core.config import compose

    imgs, deps, P, K = scene
    root = write_dvmvs(tmp_path / "w", imgs, deps, np.linalg.inv(P), K)
    cfg = compose("posestream_cli", ["dataset=dvmvs", f"dataset.root={root}", "dataset.poses.convention=w2c"])
    np.testing.assert_allclose(open_dataset(cfg.dataset).gt_poses, P, atol=1e-9)


def test_z_up_method_without_alignment_warns(caplog):
    """align_gravity=false with a method whose networks expect z-up: the runner says so."""
    from livepose.core.runner import _align_gravity

    P = np.tile(np.eye(4), (20, 1, 1))
    for k in range(20):  # a y-up capture: cameras level, y (image down) along -y world
        P[k, :3, :3] = _rot([0, 1, 0], 18 * k) @ np.diag([1.0, -1.0, -1.0])
    ds = SimpleNamespace(gt_poses=P, describe=lambda: "fake")
    stream = SimpleNamespace(poses=P)
    atlas = SimpleNamespace(z_up=True, name="atlas")
    with caplog.at_level(logging.WARNING, logger="livepose.run"):
        _align_gravity(False, atlas, ds, stream)
    msgs = [r.getMessage() for r in caplog.records if r.name == "livepose.run"]
    assert len(msgs) == 1 and "method=atlas expects a z-up world, but the scene's up is [0.0, 1.0, 0.0] (90 deg off +z)" in msgs[0]
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="livepose.run"):
        _align_gravity(False, SimpleNamespace(z_up=False, name="rgbd"), ds, stream)
    assert not caplog.records
