"""posestream=simulated: invariants of the SLAM simulator, presets, calibration."""

from __future__ import annotations

import numpy as np
import pytest

from livepose.core.errors import ConfigError
from livepose.core.posestream import make_posestream
from livepose.core.posestream.ops import stream_stats
from livepose.core.posestream.simulator import PRESETS, params_from_config, simulate_stream


@pytest.fixture(scope="module")
def synthetic():
    from livepose.core.datasets import open_dataset

    return open_dataset({"name": "synthetic"})


def _centre_error(stream, gt, t):
    cur = stream.poses_at(t, len(gt))
    ok = np.isfinite(cur).all(axis=(1, 2))
    return np.linalg.norm(cur[ok, :3, 3] - gt[ok, :3, 3], axis=1), ok


def test_invariants(synthetic):
    gt = synthetic.gt_poses
    s = make_posestream({"name": "simulated", "preset": "scannet_like", "seed": 0}, synthetic)
    n = len(gt)
    own = s.issued == s.frame
    # every frame's first estimate is issued at its own index, exactly once
    np.testing.assert_array_equal(np.sort(s.frame[own]), np.arange(n))
    first_issue = np.full(n, n)
    np.minimum.at(first_issue, s.frame, s.issued)
    np.testing.assert_array_equal(first_issue, np.arange(n))
    assert np.all(s.frame <= s.issued) and np.all(np.diff(s.issued) >= 0)
    # estimates are rigid (lost ones aside) and the bottom row is 0 0 0 1
    valid = np.isfinite(s.poses).all(axis=(1, 2))
    R = s.poses[valid, :3, :3]
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_array_equal(s.poses[:, 3], np.broadcast_to([0, 0, 0, 1], (len(s), 4)))
    # drift: the online estimates wander; after the final optimisation all are close to GT
    online = s.poses[own][np.argsort(s.frame[own])]
    ok = np.isfinite(online).all(axis=(1, 2))
    drift = np.linalg.norm(online[ok, :3, 3] - gt[ok, :3, 3], axis=1)
    assert drift.max() > 0.3
    final, ok_final = _centre_error(s, gt, n - 1)
    assert ok_final.all() and final.max() < 0.05
    # lost stretches exist and are re-estimated later
    assert (~valid).any()
    lost_frames = s.frame[~valid]
    assert all(np.isfinite(s.poses_at(n - 1)[f]).all() for f in lost_frames)
    # local refinement at ~3 Hz: many events, each touching a window of recent frames
    st = stream_stats(s)
    assert st["n_update_events"] >= n / 10 - 2
    assert s.meta["loop_closures"], "the synthetic path revisits its start: a loop closure"


def test_deterministic_and_seeded(synthetic):
    gt = synthetic.gt_poses
    a = simulate_stream(gt, "scannet_like", seed=3)
    b = simulate_stream(gt, "scannet_like", seed=3)
    c = simulate_stream(gt, "scannet_like", seed=4)
    np.testing.assert_array_equal(a.issued, b.issued)
    assert np.array_equal(a.poses, b.poses, equal_nan=True)
    assert len(a) != len(c) or not np.array_equal(a.poses, c.poses, equal_nan=True)


def test_presets_are_ordered(synthetic):
    gt = synthetic.gt_poses
    med = {}
    for name in ("mild", "scannet_like", "severe"):
        st = stream_stats(simulate_stream(gt, name, seed=0))
        med[name] = st["frac_ge_0_5m"] + st["median_update_m"]
    assert med["mild"] < med["scannet_like"] < med["severe"]


def test_missing_gt_frames_are_lost_forever():
    gt = np.tile(np.eye(4), (120, 1, 1))
    gt[:, 0, 3] = np.linspace(0, 4, 120)
    gt[50] = np.nan
    s = simulate_stream(gt, "mild", seed=0)
    assert (s.frame == 50).sum() == 1 and not np.isfinite(s.poses[s.frame == 50]).all()


def test_config_errors():
    with pytest.raises(ConfigError, match="preset='nope' is unknown"):
        params_from_config({"preset": "nope"})
    with pytest.raises(ConfigError, match="params.bogus is not a simulator parameter"):
        params_from_config({"preset": "mild", "params": {"bogus": 1}})
    p = params_from_config({"preset": "mild", "params": {"lost_per_min": 2}})
    assert p.lost_per_min == 2 and p.drift_bias_m_per_m == PRESETS["mild"].drift_bias_m_per_m


def _assert_scannet_like(st):
    assert 0.95 <= st["frac_updated"] <= 1.0
    assert 0.15 <= st["frac_ge_0_5m"] <= 0.35
    assert 0.02 <= st["frac_ge_2m"] <= 0.08


def test_scannet_like_calibration_on_synthetic(synthetic):
    """The paper's ScanNet statistics (98% updated, 25% >= 0.5 m, 5% >= 2 m), within tolerance."""
    st = stream_stats(make_posestream({"name": "simulated", "preset": "scannet_like", "seed": 0}, synthetic))
    _assert_scannet_like(st)


@pytest.mark.shared
def test_scannet_like_calibration_on_hololens(hololens_dir):
    from livepose.core.datasets import open_dataset

    ds = open_dataset({"name": "dvmvs", "root": str(hololens_dir)})
    st = stream_stats(make_posestream({"name": "simulated", "preset": "scannet_like", "seed": 0}, ds))
    _assert_scannet_like(st)
