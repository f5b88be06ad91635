"""posestream=simulated: invariants of the SLAM simulator, presets, calibration."""

from __future__ import annotations

import re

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
    # the online estimates wander (slips, relocalisations); the last ones are what the online
    # optimisation holds at the end: every frame valid, mean error well under the paper's
    # 15 cm (BundleFusion's final poses: 5 cm mean error, under 15 cm in 97 % of scenes)
    online = s.poses[own][np.argsort(s.frame[own])]
    ok = np.isfinite(online).all(axis=(1, 2))
    drift = np.linalg.norm(online[ok, :3, 3] - gt[ok, :3, 3], axis=1)
    assert drift.max() > 0.3
    final, ok_final = _centre_error(s, gt, n - 1)
    assert ok_final.all() and final.mean() < 0.05 and final.max() < 0.15
    # an event issues each frame once
    pairs = s.issued * n + s.frame
    assert np.unique(pairs).size == pairs.size
    # lost stretches exist and are re-estimated later
    assert (~valid).any()
    lost_frames = s.frame[~valid]
    assert all(np.isfinite(s.poses_at(n - 1)[f]).all() for f in lost_frames)
    # the back-end's ticks at 3 Hz: an update event every 10 frames, each touching a window of recent frames
    st = stream_stats(s)
    later = np.unique(s.issued[s.issued > s.frame])
    np.testing.assert_array_equal(later, sorted(set(range(9, n, 10)) | {n - 1}))
    assert st["n_update_events"] == later.size
    assert s.meta["loop_closures"], "the synthetic path revisits its start: a loop closure"
    assert s.meta["model"] == 2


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


@pytest.mark.parametrize("seed", range(4))
def test_every_frame_with_ground_truth_ends_valid_even_among_holes(seed):
    """Every third frame without ground truth (episodes start on such frames too): the
    others still end with a finite estimate, the holes never get one."""
    gt = np.tile(np.eye(4), (600, 1, 1))
    gt[:, 0, 3] = np.linspace(0, 6, 600)
    gt[::3] = np.nan
    s = simulate_stream(gt, "severe", seed=seed)
    has = np.isfinite(gt).all(axis=(1, 2))
    assert np.isfinite(s.poses_at(599, 600)[has]).all()
    assert not np.isfinite(s.poses[np.isin(s.frame, np.flatnonzero(~has))]).all(axis=(1, 2)).any()


def test_config_errors():
    with pytest.raises(ConfigError, match="preset='nope' is unknown"):
        params_from_config({"preset": "nope"})
    with pytest.raises(ConfigError, match="params.bogus is not a simulator parameter"):
        params_from_config({"preset": "mild", "params": {"bogus": 1}})
    p = params_from_config({"preset": "mild", "params": {"lost_per_min": 2}})
    assert p.lost_per_min == 2 and p.drift_bias_m_per_m == PRESETS["mild"].drift_bias_m_per_m
    # hostile numbers: each names the field and what was expected
    for key, value, expected in (
        ("slip_m", -1, "slip_m: expected a finite number >= 0, got -1.0"),
        ("jitter_trans_m", "nan", "jitter_trans_m: expected a finite number >= 0, got nan"),
        ("reloc_jump_m", "inf", "reloc_jump_m: expected a finite number >= 0, got inf"),
        ("refine_hz", 0, "refine_hz: expected a rate > 0"),
        ("lost_min_s", 9, "lost_min_s (9.0) must not exceed lost_max_s"),
        ("refine_gain", 1.5, "refine_gain: expected a fraction in [0, 1]"),
        ("loop_angle_deg", 200, "loop_angle_deg: expected an angle in [0, 180]"),
        ("slip_m", "__import__('os')", "params.slip_m must be a number"),
    ):
        with pytest.raises(ConfigError, match=re.escape(expected)):
            params_from_config({"preset": "scannet_like", "params": {key: value}})
    with pytest.raises(ConfigError, match="posestream.params: expected a mapping"):
        params_from_config({"params": [1, 2]})
    with pytest.raises(ConfigError, match="preset='bogus' is unknown"):
        simulate_stream(np.tile(np.eye(4), (5, 1, 1)), "bogus")
    with pytest.raises(ConfigError, match="posestream.fps: expected a frame rate > 0"):
        simulate_stream(np.tile(np.eye(4), (5, 1, 1)), "mild", fps=0.0)


def _first_estimates(stream, n):
    own = stream.issued == stream.frame
    out = np.full((n, 4, 4), np.nan)
    out[stream.frame[own]] = stream.poses[own]
    return out


def test_slips_jump_hold_and_are_undone(synthetic):
    """A slip is a jump of about slip_m (no ramp the keyframe filter would count as motion),
    held until the back-end re-registers the track, when every slipped frame is re-issued."""
    gt = synthetic.gt_poses
    n = len(gt)
    s = simulate_stream(gt, "scannet_like", seed=0)
    first = _first_estimates(s, n)
    err = np.linalg.norm(first[:, :3, 3] - gt[:, :3, 3], axis=1)
    assert s.meta["slips"]
    for start, end, fix in s.meta["slips"]:
        assert end == start + 1 and fix % 10 == 9  # a one-frame jump; undone at a back-end tick
        inside = err[start:fix]
        assert inside.min() > 0.3 and inside.max() - inside.min() < 0.1  # the same error throughout
        assert err[start - 1] < 0.15 and err[fix] < 0.15  # the track before and after is fine
        fixed = s.poses_at(fix, n)[start:fix]
        assert np.linalg.norm(fixed[:, :3, 3] - gt[start:fix, :3, 3], axis=1).max() < 0.15
        re_issued = np.sort(s.frame[s.issued == fix])
        assert set(range(start, fix)) <= set(re_issued.tolist())


def test_loop_closures_correct_only_what_no_closure_held_yet():
    """Revisiting a mapped place corrects the drift since the last closure, over the frames
    since then: an old frame is not re-issued by a later closure (BundleFusion: corrections
    land where the new constraints are)."""
    from livepose.core.datasets import open_dataset

    gt = open_dataset({"name": "synthetic", "n_frames": 1000, "loops": 3}).gt_poses
    s = simulate_stream(gt, "scannet_like", seed=0)
    loops = s.meta["loop_closures"]
    fixes = {fix for _, _, fix in s.meta["slips"]} | {t for t in range(len(gt)) if t % 10 == 9}  # ticks
    assert len(loops) >= 4
    for (_, t_prev), (_, t) in zip(loops, loops[1:]):
        touched = s.frame[s.issued == t]
        assert touched.min() > t_prev, f"the closure at {t} re-issued frame {touched.min()}, held by the closure at {t_prev}"
    assert all(t in fixes for _, t in loops)  # at a tick


def test_tracking_is_smooth_and_keyframes_follow_the_ground_truth(synthetic):
    """The first estimates' frame-to-frame error is at the level of real RGB-D odometry and
    the keyframe filter picks about as many keyframes as on the ground truth (issue 23)."""
    from livepose.core.posestream.analysis import initial_estimates, relative_pose_error, replay_filter
    from livepose.core.posestream.static import static_stream

    gt = synthetic.gt_poses
    s = simulate_stream(gt, "scannet_like", seed=0)
    rpe = relative_pose_error(initial_estimates(s, len(gt)), gt).summary()
    assert rpe["rpe_trans_median_mm"] <= 8.0 and rpe["rpe_trans_p95_mm"] <= 20.0 and rpe["rpe_rot_median_deg"] <= 0.3
    kf, kf_gt = len(replay_filter(s).keyframes), len(replay_filter(static_stream(gt)).keyframes)
    assert abs(kf / kf_gt - 1) <= 0.25


def test_bundle_updates_do_not_grow_with_the_scene():
    """On a 2000-frame room walked six times, a bundle is updated about once at most, and
    the last quarter updates its bundles no more often than the first half did (the old
    model: 9 updates per bundle at 2000 frames, rising with every lap)."""
    from livepose.core.datasets import open_dataset
    from livepose.core.posestream.analysis import replay_filter

    gt = open_dataset({"name": "synthetic", "n_frames": 2000, "loops": 6}).gt_poses
    r = replay_filter(simulate_stream(gt, "scannet_like", seed=0))
    assert r.n_bundles > 40
    assert r.n_updates / r.n_bundles < 1.5
    growth = r.growth()
    assert growth[3]["updates_per_bundle_in_slice"] <= 0.5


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
    s = make_posestream({"name": "simulated", "preset": "scannet_like", "seed": 0}, ds)
    _assert_scannet_like(stream_stats(s))


@pytest.mark.shared
def test_smooth_tracking_and_keyframes_on_hololens(hololens_dir):
    from livepose.core.datasets import open_dataset
    from livepose.core.posestream.analysis import initial_estimates, relative_pose_error, replay_filter
    from livepose.core.posestream.static import static_stream

    ds = open_dataset({"name": "dvmvs", "root": str(hololens_dir)})
    gt = ds.gt_poses
    s = make_posestream({"name": "simulated", "preset": "scannet_like", "seed": 0}, ds)
    rpe = relative_pose_error(initial_estimates(s, len(gt)), gt).summary()
    assert rpe["rpe_trans_median_mm"] <= 8.0
    kf, kf_gt = len(replay_filter(s).keyframes), len(replay_filter(static_stream(gt)).keyframes)
    assert abs(kf / kf_gt - 1) <= 0.25
