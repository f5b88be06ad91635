"""What ``posestream stats`` measures, on hand-built streams whose answer is known, and the
filter replay against a real OnlineSession."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from livepose.core.posestream import analysis
from livepose.core.posestream.ops import sort_stream
from livepose.core.posestream.static import static_stream
from livepose.core.posestream.stream import PoseStream


def _line(n: int, step_m: float) -> np.ndarray:
    """(n, 4, 4) a camera moving along world x by ``step_m`` per frame."""
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, 0, 3] = step_m * np.arange(n)
    return gt


def _rz(deg: float) -> np.ndarray:
    r = np.eye(4)
    r[:3, :3] = Rotation.from_euler("z", deg, degrees=True).as_matrix()
    return r


def _session_replay(stream: PoseStream, n: int, filter_cfg=None):
    """The reference: a real OnlineSession driven as the runner drives it, a method that does nothing."""
    from livepose.core.interfaces import Deintegrator, Frame, Integrator, MethodParts, Reconstruction
    from livepose.core.scheduler import LazyFrame, OnlineSession

    class Nothing(Reconstruction):
        def extract_mesh(self):
            raise NotImplementedError

        def state_dict(self):
            return {}

        def load_state_dict(self, state):
            pass

        def memory_bytes(self):
            return 0

    class Add(Integrator):
        def integrate(self, reconstruction, bundle):
            pass

    class Remove(Deintegrator):
        def deintegrate(self, reconstruction, bundle):
            pass

    session = OnlineSession(MethodParts(Nothing, Add(), Remove()), "deintegrate", filter_cfg)
    by_step = {t: poses for t, poses in stream.events() if t < n}
    blank = np.zeros((1, 1, 3), np.uint8)
    updates = []
    for t in range(n):
        issued = dict(by_step.get(t, {}))
        session.add_frame(LazyFrame(t, lambda t=t: Frame(t, blank, np.eye(3))), issued.pop(t, None))
        session.update_poses({f: p for f, p in issued.items() if f < n})
        updates += [(t, e.bundle_id) for e in session.step() if e.kind == "update"]
    return session.keyframes, updates


# ----------------------------------------------------------------------------- keyframes and the filter replay


def test_keyframes_on_known_paths():
    # 3 cm per frame: 9 cm < 10 cm after three frames, 12 cm after four -> every fourth frame
    r = analysis.replay_filter(static_stream(_line(100, 0.03)))
    assert r.keyframes == list(range(0, 100, 4))
    # turning on the spot by 4 deg per frame: 12 deg < 15, 16 deg -> every fourth frame again
    spin = np.stack([_rz(4.0 * k) for k in range(40)])
    assert analysis.replay_filter(static_stream(spin)).keyframes == list(range(0, 40, 4))
    # the filter's settings count: 7 cm keyframes on the same line -> every third frame
    assert analysis.replay_filter(static_stream(_line(100, 0.03)), filter_cfg={"keyframe_translation_m": 0.07}).keyframes == list(range(0, 100, 3))


def test_bundle_updates_and_growth_on_a_hand_built_stream():
    gt = _line(144, 0.03)  # keyframes 0, 4, ..., 140: 36, four bundles of nine
    base = static_stream(gt)
    bundle0 = list(range(0, 36, 4))
    bundle1 = list(range(36, 72, 4))
    moved0 = gt[bundle0].copy()
    moved0[:, 1, 3] += 0.06  # 9 views x 6 cm = 0.54 m >= 0.45: an update
    moved1 = gt[bundle1].copy()
    moved1[:, 1, 3] += 0.04  # 9 x 4 cm = 0.36 m: below the threshold
    t_upd = 100
    s = sort_stream(
        np.concatenate([base.issued, np.full(18, t_upd)]),
        np.concatenate([base.frame, bundle0, bundle1]),
        np.concatenate([base.poses, moved0, moved1]),
    )
    r = analysis.replay_filter(s, 144)
    assert r.n_bundles == 4 and r.n_updates == 1
    assert r.update_t.tolist() == [t_upd] and r.update_bundle.tolist() == [0]
    np.testing.assert_array_equal(r.updates_per_bundle(), [1, 0, 0, 0])
    growth = r.growth()
    assert [g["upto_frame"] for g in growth] == [36, 72, 108, 144]
    # bundles are full at keyframes 32, 68, 104, 140; the update comes in the third quarter
    assert [g["bundles"] for g in growth] == [1, 2, 3, 4]
    assert [g["updates"] for g in growth] == [0, 0, 1, 1]
    assert [g["updates_per_bundle_in_slice"] for g in growth] == [0.0, 0.0, 1 / 3, 0.0]
    # the same on a real session
    assert _session_replay(s, 144) == (r.keyframes, [(t_upd, 0)])


def _lost_and_regained_stream() -> tuple[PoseStream, int]:
    """Keyframe 8 is lost (t=20) when its bundle is made (t=32), regained at t=50; keyframe 4 is lost at t=60."""
    n = 80
    gt = _line(n, 0.03)
    s = static_stream(gt)
    lost = np.full((4, 4), np.nan)
    extra_t, extra_f, extra_p = [20, 50, 60], [8, 8, 4], [lost, gt[8], lost]
    return sort_stream(np.concatenate([s.issued, extra_t]), np.concatenate([s.frame, extra_f]), np.concatenate([s.poses, extra_p])), n


def test_lost_and_regained_views_update_their_bundle():
    stream, n = _lost_and_regained_stream()
    r = analysis.replay_filter(stream, n)
    assert r.keyframes[:3] == [0, 4, 8] and r.bundle_created[0] == 32
    assert list(zip(r.update_t.tolist(), r.update_bundle.tolist())) == [(50, 0), (60, 0)]


@pytest.mark.parametrize("filter_cfg", [None, {"max_updates_per_step": 1, "rotation_weight_m_per_rad": 0.5, "update_threshold_m": 0.2}])
def test_replay_matches_an_online_session(filter_cfg):
    from livepose.core.datasets import open_dataset
    from livepose.core.posestream.simulator import simulate_stream

    gt = open_dataset({"name": "synthetic"}).gt_poses
    for stream, n in ((simulate_stream(gt, "severe", seed=1), len(gt)), _lost_and_regained_stream()):
        r = analysis.replay_filter(stream, n, filter_cfg)
        keyframes, updates = _session_replay(stream, n, filter_cfg)
        assert r.keyframes == keyframes
        assert list(zip(r.update_t.tolist(), r.update_bundle.tolist())) == updates
        assert r.n_updates > 0


# ----------------------------------------------------------------------------- tracking error


def test_initial_estimates_are_those_issued_at_their_own_frame():
    gt = _line(5, 0.1)
    later = gt[1].copy()
    later[0, 3] += 1.0
    s = sort_stream([0, 1, 2, 3, 4, 3], [0, 1, 2, 3, 4, 1], np.concatenate([gt, later[None]]))
    init = analysis.initial_estimates(s)
    np.testing.assert_array_equal(init, gt)
    np.testing.assert_array_equal(analysis.final_estimates(s)[1], later)


def test_relative_pose_error_known_values():
    n = 50
    gt = _line(n, 0.007)
    # a rigid offset of the whole trajectory (world frame) is no relative error
    offset = _rz(3.0)
    offset[:3, 3] = [0.4, -0.2, 0.1]
    rpe = analysis.relative_pose_error(offset @ gt, gt)
    assert rpe.frames.tolist() == list(range(1, n)) and np.allclose(rpe.trans_m, 0, atol=1e-12) and np.allclose(rpe.rot_deg, 0, atol=1e-6)
    np.testing.assert_allclose(rpe.motion_m, 0.007)
    # alternating +-2 mm along the camera's x: every pair is 4 mm off
    wobble = gt.copy()
    wobble[:, 0, 3] += 0.002 * (-1.0) ** np.arange(n)
    s = analysis.relative_pose_error(wobble, gt).summary()
    assert s["rpe_trans_median_mm"] == pytest.approx(4.0) and s["rpe_trans_p95_mm"] == pytest.approx(4.0)
    # alternating +-0.1 deg about the camera's z: every pair is 0.2 deg off
    turned = np.stack([g @ _rz(0.1 * (-1.0) ** k) for k, g in enumerate(gt)])
    s = analysis.relative_pose_error(turned, gt).summary()
    assert s["rpe_rot_median_deg"] == pytest.approx(0.2, rel=1e-6)
    # pairs with a lost estimate or reference are left out
    holed = wobble.copy()
    holed[10] = np.nan
    assert analysis.relative_pose_error(holed, gt).frames.size == n - 3
    with pytest.raises(ValueError, match="two \\(N, 4, 4\\) arrays"):
        analysis.relative_pose_error(gt[:3], gt)


def test_rotation_angle_survives_a_slightly_non_orthonormal_rotation():
    r = Rotation.from_euler("z", 0.1, degrees=True).as_matrix()[None] * (1 + 1e-5)  # a pose file's rounding
    assert np.degrees(analysis.rotation_angles(r))[0] == pytest.approx(0.1, rel=1e-3)


# ----------------------------------------------------------------------------- updates per frame


def test_updates_per_frame_and_distribution():
    gt = _line(4, 0.1)
    s = sort_stream([0, 1, 2, 3, 1, 2, 3, 3], [0, 1, 2, 3, 0, 0, 0, 1], np.concatenate([gt, gt[[0, 0, 0, 1]]]))
    counts = analysis.updates_per_frame(s)
    np.testing.assert_array_equal(counts, [3, 1, 0, 0])
    d = analysis.count_distribution(counts)
    assert d["median"] == 0.5 and d["max"] == 3
    assert d["percent_by_count"] == {"0": 50.0, "1": 25.0, "3-4": 25.0}
