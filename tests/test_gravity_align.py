"""Gravity alignment (``align_gravity``): up from camera orientations, one rotation for GT and stream."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from livepose.core.config import compose
from livepose.core.datasets import open_dataset
from livepose.core.datasets.aligned import GravityAligned, estimate_up, rotation_to_z_up, transform_poses
from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.interfaces import MethodSpec
from livepose.core.posestream import make_posestream
from livepose.core.runner import _align_gravity, run_online


pytestmark = pytest.mark.usefixtures("keep_logging")


def _rot(axis, deg) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = math.radians(deg)
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + math.sin(t) * K + (1 - math.cos(t)) * K @ K
    return T


def _angle(u, v) -> float:
    return math.degrees(math.acos(float(np.clip(np.dot(u, v) / np.linalg.norm(u) / np.linalg.norm(v), -1, 1))))


def _upright_cameras(yaws_deg, pitch_deg) -> np.ndarray:
    """z-up world, OpenCV cameras: x right (horizontal), y down, z forward, pitched down."""
    out = []
    for yaw in np.radians(yaws_deg):
        p = math.radians(pitch_deg)
        fwd = np.array([math.cos(p) * math.cos(yaw), math.cos(p) * math.sin(yaw), -math.sin(p)])
        right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
        down = np.cross(fwd, right)
        T = np.eye(4)
        T[:3, :3] = np.stack([right, down, fwd], axis=1)
        T[:3, 3] = np.random.default_rng(len(out)).normal(size=3)
        out.append(T)
    return np.stack(out)


def test_up_ignores_a_constant_downward_pitch():
    # looking down 35 deg over a 60 deg yaw range: minus the mean y axis is ~30 deg off, the x axes are not
    poses = _upright_cameras(np.linspace(0, 60, 20), 35.0)
    assert _angle(-poses[:, :3, 1].mean(0), [0, 0, 1]) > 25
    assert _angle(estimate_up(poses), [0, 0, 1]) < 1e-6
    tilted = transform_poses(_rot([1, 2, 0], 70), poses)
    up = estimate_up(tilted)
    assert _angle(up, _rot([1, 2, 0], 70)[:3, :3] @ [0, 0, 1]) < 1e-6
    T = rotation_to_z_up(up)
    assert np.allclose(T[:3, :3] @ up, [0, 0, 1]) and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))
    assert _angle(estimate_up(transform_poses(T, tilted)), [0, 0, 1]) < 1e-6
    # up = -z exactly: a half turn, still a rotation
    T = rotation_to_z_up(np.array([0.0, 0.0, -1.0]))
    assert np.allclose(T[:3, :3] @ [0, 0, -1], [0, 0, 1]) and np.isclose(np.linalg.det(T[:3, :3]), 1)


def test_too_few_poses_is_a_clear_error():
    poses = np.full((5, 4, 4), np.nan)
    poses[0] = np.eye(4)
    with pytest.raises(DataFormatError, match="align_gravity: my scene: need at least 3 valid .* got 1"):
        estimate_up(poses, "my scene")


def _spec(z_up: bool) -> MethodSpec:
    return MethodSpec(name="probe", description="", build=lambda cfg: None, z_up=z_up)


def test_a_y_up_scene_is_turned_z_up_with_its_stream():
    base = open_dataset(dict(compose("run", ["dataset.n_frames=40", "dataset.height=60", "dataset.width=80"]).dataset))
    y_up = GravityAligned(base, _rot([1, 0, 0], -90))  # z-up room -> y-up world, as the hololens sample
    assert _angle(estimate_up(y_up.gt_poses), [0, 1, 0]) < 5
    cfg = compose("run", ["posestream=simulated"])
    stream = make_posestream(cfg.posestream, y_up)

    same = _align_gravity("auto", _spec(z_up=False), y_up, stream)
    assert same[0] is y_up and same[1] is stream  # methods without 3D priors are left alone
    untouched = _align_gravity("auto", _spec(z_up=True), base, make_posestream(cfg.posestream, base))
    assert untouched[0] is base  # the synthetic room is z-up already (within 10 deg)
    with pytest.raises(ConfigError, match="align_gravity: expected true, false or auto, got 'yes'"):
        _align_gravity("yes", _spec(z_up=True), y_up, stream)

    aligned, moved = _align_gravity("auto", _spec(z_up=True), y_up, stream)
    assert isinstance(aligned, GravityAligned)
    assert _angle(estimate_up(aligned.gt_poses), [0, 0, 1]) < 1e-6
    # one rigid transform for GT and estimates: every estimate keeps its error relative to the GT
    g0, g1 = y_up.gt_poses, aligned.gt_poses
    for k in range(0, len(stream), max(1, len(stream) // 50)):
        f = int(stream.frame[k])
        if np.isfinite(stream.poses[k]).all():
            err_before = np.linalg.inv(g0[f]) @ stream.poses[k]
            err_after = np.linalg.inv(g1[f]) @ moved.poses[k]
            assert np.allclose(err_before, err_after, atol=1e-9)
    assert np.array_equal(moved.issued, stream.issued) and np.array_equal(moved.frame, stream.frame)
    f = aligned.frame(7)
    assert np.allclose(f.gt_pose, g1[7]) and np.array_equal(f.depth, y_up.frame(7).depth)
    mesh, mesh0 = aligned.gt_mesh(), y_up.gt_mesh()
    assert np.allclose(mesh.vertices, mesh0.vertices @ aligned.T[:3, :3].T + aligned.T[:3, 3])


def test_an_aligned_run_scores_like_the_plain_one(tmp_path):
    """Metrics are invariant to one rotation of reconstruction and GT (up to voxel-grid placement)."""
    tiny = ["dataset.n_frames=80", "dataset.height=120", "dataset.width=160", "method.voxel_size=0.08",
            "eval.stride=8", "eval.trim=false", "eval.workers=1", "save_meshes=false"]
    plain = run_online(compose("run", tiny), tmp_path / "plain")
    aligned = run_online(compose("run", [*tiny, "align_gravity=true"]), tmp_path / "aligned")
    assert plain["align_gravity"] is False and aligned["align_gravity"] is True
    assert json.loads((tmp_path / "aligned" / "metrics.json").read_text())["align_gravity"] is True
    assert aligned["fscore"] > 0.5 and abs(aligned["fscore"] - plain["fscore"]) < 0.05
    assert abs(aligned["chamfer"] - plain["chamfer"]) < 0.01
