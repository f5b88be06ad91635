"""The SLAM's geometry without images: robust rigid fit, SE(3), the robust pose graph, ATE."""

from __future__ import annotations

import numpy as np
import pytest

from livepose.core.posestream.slam.geometry import invert, ransac_rigid, relative_motion, rigid_fit
from livepose.core.posestream.slam.posegraph import Edge, PoseGraph, point_information, se3_exp, se3_log
from livepose.core.posestream.accuracy import ate_rmse


def _transform(seed: int = 1) -> np.ndarray:
    return se3_exp(np.random.default_rng(seed).normal(0, [0.4, 0.4, 0.4, 1.0, 1.0, 1.0]))


def test_rigid_fit_is_exact_and_rejects_bad_shapes():
    rng = np.random.default_rng(0)
    T = _transform()
    P = rng.uniform(-2, 2, (40, 3))
    Q = P @ T[:3, :3].T + T[:3, 3]
    assert np.allclose(rigid_fit(P, Q), T, atol=1e-10)
    # a reflection is never returned: mirrored points give the best proper rotation
    R = rigid_fit(P, Q * [1, 1, -1])[:3, :3]
    assert np.linalg.det(R) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="rigid_fit"):
        rigid_fit(P[:2], Q[:2])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ransac_recovers_a_known_transform_with_half_outliers(seed):
    rng = np.random.default_rng(seed)
    T = _transform(seed + 10)
    n = 400
    P = rng.uniform(-2, 2, (n, 3)) + [0, 0, 3]
    Q = P @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.005, (n, 3))
    outlier = rng.permutation(n) < n // 2  # exactly 50 %
    Q[outlier] = rng.uniform(-3, 3, (outlier.sum(), 3)) + [0, 0, 3]
    # one batch of 128 samples: 99 % confidence at 50 % inliers needs 35 (no second batch to lean on)
    fit = ransac_rigid(P, Q, 0.04, iterations=128, rng=np.random.default_rng(seed), max_iterations=128)
    assert fit is not None
    dt, dr = relative_motion(fit.transform, T)
    assert dt < 0.005 and dr < 0.2
    # the inliers are the true correspondences (a random outlier may land within 4 cm: allow a few)
    assert (fit.inliers == ~outlier).mean() > 0.99
    assert fit.rmse < 0.015
    # a plain least-squares fit on all points is far off: the outliers matter
    dt_ls, _ = relative_motion(rigid_fit(P, Q), T)
    assert dt_ls > 0.1


def test_ransac_fails_cleanly_without_agreement():
    rng = np.random.default_rng(3)
    P, Q = rng.uniform(-2, 2, (60, 3)), rng.uniform(-2, 2, (60, 3))
    assert ransac_rigid(P, Q, 0.01, min_inliers=20, rng=rng) is None
    assert ransac_rigid(P[:2], Q[:2], 0.04) is None  # too few correspondences
    collinear = np.outer(np.linspace(0, 1, 30), [1.0, 0.0, 0.0])
    assert ransac_rigid(collinear, collinear, 0.04) is None  # every sample is degenerate


def test_se3_exp_log_round_trip():
    rng = np.random.default_rng(4)
    xi = rng.normal(0, 0.7, (200, 6))
    assert np.abs(se3_log(se3_exp(xi)) - xi).max() < 1e-9
    near_pi = np.array([np.pi - 1e-5, 0, 0, 0.3, -0.2, 1.0])
    assert np.allclose(se3_exp(se3_log(se3_exp(near_pi))), se3_exp(near_pi), atol=1e-6)
    T = se3_exp(xi[:5])
    assert np.allclose(invert(T) @ T, np.eye(4), atol=1e-12)


def _circle(n: int, radius: float = 2.0) -> np.ndarray:
    poses = []
    for k in range(n):
        a = 2 * np.pi * k / n
        c, s = np.cos(a), np.sin(a)
        T = np.eye(4)
        T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
        T[:3, 3] = [radius * np.sin(a), 0.0, radius * np.cos(a)]
        poses.append(T)
    return np.array(poses)


def _drifting_graph(n: int = 40, seed: int = 4):
    rng = np.random.default_rng(seed)
    gt = _circle(n)
    info = point_information(rng.uniform(-1, 1, (150, 3)) + [0, 0, 3], 0.02)
    est = [gt[0]]
    bias = se3_exp(np.array([0.0, 0.001, 0.0, 0.004, 0.0, 0.0]))  # a steady drift ...
    for k in range(1, n):
        Z = invert(gt[k - 1]) @ gt[k] @ bias @ se3_exp(np.r_[rng.normal(0, 0.006, 3), rng.normal(0, 0.01, 3)])  # ... and a random walk
        est.append(est[-1] @ Z)
    g = PoseGraph(prune_m=0.1, sigma_m=0.02)
    for k in range(n):
        g.add_node(k, est[k], fixed=(k == 0))
    for k in range(1, n):
        g.add_edge(Edge(k - 1, k, invert(est[k - 1]) @ est[k], info))
    return g, gt, np.array(est), info


def test_pose_graph_loop_removes_drift_and_prunes_a_wrong_loop():
    g, gt, est, info = _drifting_graph()
    n = len(gt)
    before = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
    g.add_edge(Edge(0, n - 1, invert(gt[0]) @ gt[n - 1], info, loop=True, n_points=150))  # the true loop
    wrong = g.add_edge(Edge(8, 28, invert(gt[8]) @ gt[28] @ se3_exp(np.array([0, 0.6, 0, 1.0, 0, 0])), info, loop=True, n_points=150))
    report = g.optimize()
    after = np.linalg.norm(np.stack([g.poses[k][:3, 3] for k in range(n)]) - gt[:, :3, 3], axis=1)
    assert wrong.pruned and [(p[0], p[1]) for p in report.pruned] == [(8, 28)]
    assert report.loops_active == 1
    assert before[-1] > 0.25  # there was drift to remove ...
    assert after[-1] < 0.05 * before[-1]  # ... the end of the loop meets its start again ...
    assert after.mean() < 0.75 * before.mean()  # ... and the correction is spread over the loop
    assert np.allclose(g.poses[0], gt[0])  # the gauge node stayed put


def test_pose_graph_without_loops_keeps_the_chain():
    g, gt, est, _ = _drifting_graph(n=12)
    g.optimize()
    assert np.allclose(np.stack([g.poses[k] for k in range(12)]), est, atol=1e-8)


def test_ate_ignores_rigid_motion_and_lost_frames():
    gt = _circle(30)
    T = _transform(7)
    moved = T @ gt
    ate, n = ate_rmse(moved, gt)
    assert ate < 1e-9 and n == 30
    noisy = moved.copy()
    noisy[:, :3, 3] += np.random.default_rng(1).normal(0, 0.05, (30, 3))
    noisy[3] = np.nan  # lost: left out
    ate, n = ate_rmse(noisy, gt)
    assert n == 29 and 0.05 < ate < 0.12
    assert np.isnan(ate_rmse(noisy[:2], gt[:2])[0])
