"""Keyframes, bundles and the update filter on hand-built pose sequences (fake linear method)."""

from __future__ import annotations

import numpy as np
import pytest

from livepose.core.errors import ConfigError
from livepose.core.scheduler import FilterConfig, OnlineSession
from scheduler_helpers import LOST, CountGrid, count_parts, make_frame, pose_at


def _session(strategy="deintegrate", **filt):
    return OnlineSession(count_parts(), strategy, filt)


def _feed(session, poses, updates=None):
    """Add one frame per pose (pose i for frame i); ``updates[t]`` = {frame: pose} issued at step t."""
    events = []
    updates = updates or {}
    for t, pose in enumerate(poses):
        session.add_frame(make_frame(t), pose)
        session.update_poses(updates.get(t, {}))
        events.append(session.step())
    return events


def _state_of(bundles_with_poses):
    """CountGrid after integrating each (frames, poses) once, the reference a linear method must hit."""
    parts = count_parts()
    rec = parts.new_reconstruction()
    from livepose.core.interfaces import Bundle

    for i, (frames, poses) in enumerate(bundles_with_poses):
        if frames:
            parts.integrator.integrate(rec, Bundle(i, [make_frame(f) for f in frames], np.stack(poses)))
    return rec.counts


def _integrated_by_record(session):
    return _state_of(
        [(sorted(r.integrated_poses()), [r.integrated_poses()[v] for v in sorted(r.integrated_poses())]) for r in session.bundles.values()]
    )


def test_keyframes_by_translation_and_rotation_and_lost_never_selected():
    s = _session(bundle_size=100)
    # translation: 4 cm per frame -> every third frame moves >= 10 cm from the previous keyframe
    _feed(s, [pose_at(0.04 * i) for i in range(10)])
    assert s.keyframes == [0, 3, 6, 9]

    s = _session(bundle_size=100)
    # rotation: 6 degrees per frame in place -> every third frame turned >= 15 degrees
    _feed(s, [pose_at(0.0, yaw_deg=6.0 * i) for i in range(7)])
    assert s.keyframes == [0, 3, 6]

    s = _session(bundle_size=100)
    poses = [pose_at(0.04 * i) for i in range(10)]
    poses[0] = LOST  # the first valid frame is the first keyframe
    poses[4] = LOST  # frame 4 would have been a keyframe (0.16 m from frame 1)... it is lost
    _feed(s, poses)
    assert s.keyframes == [1, 5, 8]
    assert all(i in s._frames for i in s.keyframes) and 2 not in s._frames  # only keyframes are kept


def test_keyframe_reference_is_the_previous_keyframes_current_estimate():
    s = _session(bundle_size=100)
    # frame 2 is only 8 cm from keyframe 0 as first estimated, but SLAM moved keyframe 0 back by 5 cm
    _feed(s, [pose_at(0.0), pose_at(0.04), pose_at(0.08)], updates={2: {0: pose_at(-0.05)}})
    assert s.keyframes == [0, 2]


def test_every_bundle_size_keyframes_make_a_new_bundle():
    s = _session(bundle_size=3)
    events = _feed(s, [pose_at(0.12 * i) for i in range(8)])  # every frame is a keyframe
    news = [(t, e.bundle_id, e.frames) for t, evs in enumerate(events) for e in evs if e.kind == "new"]
    assert news == [(2, 0, [0, 1, 2]), (5, 1, [3, 4, 5])]
    assert s.counts == {"new": 2, "update": 0, "skipped": 0}
    assert s.reconstruction.calls == [("+", 0, (0, 1, 2)), ("+", 1, (3, 4, 5))]
    # frames 6, 7 wait for a third keyframe
    assert s._unbundled == [6, 7]


def test_update_fires_when_the_summed_shift_crosses_the_threshold():
    s = _session(bundle_size=2, update_threshold_m=0.45)
    poses = [pose_at(0.2 * i) for i in range(6)]
    updates = {
        2: {0: pose_at(0.0, y=0.2)},  # 0.2 m: below
        3: {1: pose_at(0.2, y=0.2)},  # 0.2 + 0.2 = 0.4: below
        4: {0: pose_at(0.0, y=0.25)},  # 0.25 + 0.2 = 0.45: reaches it
    }
    events = _feed(s, poses, updates)
    kinds = [[(e.kind, e.bundle_id) for e in evs] for evs in events]
    assert kinds == [[], [("new", 0)], [], [("new", 1)], [("update", 0)], [("new", 2)]]
    update = events[4][0]
    assert update.update_distance == pytest.approx(0.45)
    assert update.frames == [0, 1] and update.latency_ms >= 0
    assert s.reconstruction.calls[-3:] == [("-", 0, (0, 1)), ("+", 0, (0, 1)), ("+", 2, (4, 5))]
    # the record now holds the new poses; the filter measures from them
    rec = s.bundles[0].integrated_poses()
    np.testing.assert_array_equal(rec[0], pose_at(0.0, y=0.25))
    assert s.bundles[0].reference[1][1, 3] == pytest.approx(0.2)
    # state == every bundle integrated once at the poses of its record
    assert s.reconstruction.counts == _integrated_by_record(s)


def test_lost_view_is_deintegrated_and_left_out_until_valid_again():
    s = _session(bundle_size=3)
    poses = [pose_at(0.2 * i) for i in range(6)]
    events = _feed(s, poses, {3: {1: LOST}, 5: {1: pose_at(0.2, z=0.01)}})
    e3 = events[3]
    assert [(e.kind, e.meta.get("lost")) for e in e3] == [("update", [1])]
    # the lost view came out and stayed out
    assert s.reconstruction.calls[1:3] == [("-", 0, (0, 1, 2)), ("+", 0, (0, 2))]
    assert events[4] == []
    e5 = [e for e in events[5] if e.kind == "update"]
    assert [(e.bundle_id, e.meta.get("regained")) for e in e5] == [(0, [1])]
    assert ("+", 0, (0, 1, 2)) in s.reconstruction.calls[-3:]
    assert s.reconstruction.counts == _integrated_by_record(s)
    assert sorted(s.bundles[0].integrated_poses()) == [0, 1, 2]


def test_view_lost_before_its_bundle_forms_joins_when_valid():
    s = _session(bundle_size=2)
    events = _feed(s, [pose_at(0.0), pose_at(0.2), pose_at(0.4), pose_at(0.6)], {1: {0: LOST}, 3: {0: pose_at(0.0)}})
    new = events[1][0]
    assert new.kind == "new" and new.meta == {"lost": [0]}
    assert s.reconstruction.calls[0] == ("+", 0, (1,))
    assert [(e.kind, e.bundle_id, e.meta.get("regained")) for e in events[3]] == [("new", 1, None), ("update", 0, [0])]


def test_cap_applies_largest_first_and_carries_the_rest_over():
    s = _session(bundle_size=1, max_updates_per_step=1, update_threshold_m=0.3)
    poses = [pose_at(0.2 * i) for i in range(6)]
    # at step 3 SLAM moves the three integrated views by 0.4, 0.6, 0.5 m
    events = _feed(s, poses, {3: {0: pose_at(0.0, y=0.4), 1: pose_at(0.2, y=0.6), 2: pose_at(0.4, y=0.5)}})
    summary = [[(e.kind, e.bundle_id, e.meta.get("reason")) for e in evs if e.kind != "new"] for evs in events]
    assert summary[3] == [("update", 1, None), ("skipped", 2, "cap"), ("skipped", 0, "cap")]
    assert [e.issued for e in events[3] if e.kind != "new"] == [True, False, False]
    assert summary[4] == [("update", 2, None), ("skipped", 0, "cap")]
    assert summary[5] == [("update", 0, None)]
    assert s.counts["update"] == 3 and s.counts["skipped"] == 3
    # carried-over updates still apply the poses current at the time they run
    assert s.reconstruction.counts == _integrated_by_record(s)
    np.testing.assert_array_equal(s.bundles[0].integrated_poses()[0], pose_at(0.0, y=0.4))


def test_cap_zero_defers_everything_and_no_cap_applies_all():
    s = _session(bundle_size=1, max_updates_per_step=None, update_threshold_m=0.3)
    events = _feed(s, [pose_at(0.2 * i) for i in range(4)], {3: {0: pose_at(0, y=1), 1: pose_at(0.2, y=1)}})
    assert sorted(e.bundle_id for e in events[3] if e.kind == "update") == [0, 1]


def test_rotation_weight_adds_the_angle_to_the_distance():
    turn = {2: {0: pose_at(0.0, yaw_deg=30.0)}}  # pure rotation of 0.5236 rad
    s = _session(bundle_size=1, update_threshold_m=0.45)
    assert not any(e.kind == "update" for evs in _feed(s, [pose_at(0.0), pose_at(0.2), pose_at(0.4)], turn) for e in evs)
    s = _session(bundle_size=1, update_threshold_m=0.45, rotation_weight_m_per_rad=1.0)
    ups = [e for evs in _feed(s, [pose_at(0.0), pose_at(0.2), pose_at(0.4)], turn) for e in evs if e.kind == "update"]
    assert len(ups) == 1 and ups[0].update_distance == pytest.approx(np.radians(30.0))


def test_no_updates_skips_once_per_crossing_and_never_touches_the_state():
    s = _session("no_updates", bundle_size=1, update_threshold_m=0.3)
    events = _feed(s, [pose_at(0.2 * i) for i in range(5)], {2: {0: pose_at(0.0, y=0.5)}})
    skipped = [(t, e.bundle_id, e.reason) for t, evs in enumerate(events) for e in evs if e.kind == "skipped"]
    assert skipped == [(2, 0, "strategy")]
    assert [e.issued for e in events[2] if e.kind == "skipped"] == [True]  # still a checkpoint: every strategy is scored there
    assert all(op == "+" for op, _, _ in s.reconstruction.calls) and len(s.reconstruction.calls) == 5
    np.testing.assert_array_equal(s.bundles[0].integrated_poses()[0], pose_at(0.0))


def test_reintegrate_adds_the_new_poses_on_top_of_the_old():
    s = _session("reintegrate", bundle_size=2, update_threshold_m=0.3)
    events = _feed(s, [pose_at(0.2 * i) for i in range(3)], {2: {0: pose_at(0.0, y=0.5)}})
    assert [e.kind for e in events[2]] == ["update"]
    old = _state_of([([0, 1], [pose_at(0.0), pose_at(0.2)])])
    new = _state_of([([0, 1], [pose_at(0.0, y=0.5), pose_at(0.2)])])
    both = {k: old.get(k, 0) + new.get(k, 0) for k in set(old) | set(new)}
    assert s.reconstruction.counts == both
    assert len(s.bundles[0].contributions) == 2


def _random_walk(seed, n=40):
    """A trajectory plus SLAM corrections: drift accumulates, loop closures pull past frames back."""
    rng = np.random.default_rng(seed)
    truth = [pose_at(0.07 * i, y=0.02 * np.sin(i / 3), yaw_deg=4 * i) for i in range(n)]
    drift = np.cumsum(rng.normal(0, 0.08, size=(n, 3)), axis=0)
    poses, updates = [], {}
    for t in range(n):
        p = truth[t].copy()
        p[:3, 3] += drift[t]
        poses.append(p)
        if t % 7 == 6:  # a correction: every earlier frame moves part of the way back to the truth
            frac = rng.uniform(0.3, 1.0)
            fix = {}
            for f in range(t):
                q = truth[f].copy()
                q[:3, 3] += (1 - frac) * drift[f] + rng.normal(0, 0.01, 3)
                fix[f] = q
            if t == 27:
                fix[3] = LOST
            updates[t] = fix
    return poses, updates


@pytest.mark.parametrize("threshold", [1e-9, 0.45])
def test_deintegrate_equals_integrating_every_bundle_once_and_from_scratch(threshold):
    poses, updates = _random_walk(seed=1)
    results = {}
    for strategy in ("deintegrate", "from_scratch", "reintegrate", "no_updates", "perfect_deintegrate"):
        s = _session(strategy, bundle_size=3, update_threshold_m=threshold)
        events = _feed(s, poses, updates)
        results[strategy] = (s, [[(e.kind, e.bundle_id) for e in evs] for evs in events])
    de, scratch = results["deintegrate"][0], results["from_scratch"][0]
    assert de.counts["update"] > 3
    # the filter's decisions do not depend on the strategy
    assert results["deintegrate"][1] == results["from_scratch"][1] == results["reintegrate"][1] \
        == results["perfect_deintegrate"][1]
    # deintegrate: each bundle sits once in the state, at the poses its record says
    assert de.reconstruction.counts == _integrated_by_record(de)
    # an exact de-integrator reaches the rebuild with the same pose state, at every threshold
    perfect = results["perfect_deintegrate"][0]
    assert perfect.reconstruction.counts == de.reconstruction.counts
    assert all(len(r.contributions) == 1 for r in perfect.bundles.values())
    assert all(len(r.contributions) <= 1 for r in de.bundles.values())
    if threshold < 1e-6:
        # every pose change is applied: both equal every bundle once at its current poses
        cur = de.current_poses()
        want = _state_of(
            [([v for v in r.views if np.isfinite(cur[v]).all()], [cur[v] for v in r.views if np.isfinite(cur[v]).all()]) for r in de.bundles.values()]
        )
        assert de.reconstruction.counts == want
        assert scratch.reconstruction.counts == want
    else:
        # from_scratch also moved the bundles whose change stayed under the threshold
        assert scratch.reconstruction.counts != de.reconstruction.counts
    assert results["reintegrate"][0].reconstruction.counts != de.reconstruction.counts


def test_deintegrate_needs_a_deintegrator():
    with pytest.raises(ConfigError, match=r"strategy=deintegrate needs .*'countgrid'.*reintegrate"):
        OnlineSession(count_parts(deintegrator=False), "deintegrate", {})
    OnlineSession(count_parts(deintegrator=False), "reintegrate", {})  # fine without one


def test_bad_inputs_have_clear_errors():
    s = _session()
    with pytest.raises(ValueError, match=r"frame 0.*shape \(3, 4\)"):
        s.add_frame(make_frame(0), np.eye(4)[:3])
    s.add_frame(make_frame(1), np.eye(4))
    with pytest.raises(ValueError, match="capture order.*frame 1 after frame 1"):
        s.add_frame(make_frame(1), np.eye(4))
    with pytest.raises(ValueError, match="frame 4"):
        s.update_poses({4: np.zeros(3)})
    with pytest.raises(TypeError, match="Frame or LazyFrame"):
        s.add_frame("frame", np.eye(4))
    with pytest.raises(ConfigError, match=r"filter: unknown setting\(s\) \['bundel_size'\]"):
        FilterConfig.from_cfg({"bundel_size": 3})
    with pytest.raises(ConfigError, match="filter.bundle_size: expected an integer >= 1, got 0"):
        FilterConfig.from_cfg({"bundle_size": 0})
    with pytest.raises(ConfigError, match="filter.update_threshold_m"):
        FilterConfig.from_cfg({"update_threshold_m": -1.0})
    with pytest.raises(ConfigError, match="filter.max_updates_per_step"):
        FilterConfig.from_cfg({"max_updates_per_step": 1.5})


def test_current_poses_and_lost_marks():
    s = _session()
    s.add_frame(make_frame(0), np.eye(4))
    s.add_frame(make_frame(1), None)
    s.step()
    cur = s.current_poses()
    assert cur.shape == (2, 4, 4) and np.isfinite(cur[0]).all() and not np.isfinite(cur[1]).any()
    assert isinstance(s.reconstruction, CountGrid) and len(s.mesh().faces) == 0


def test_lazy_frames_are_loaded_only_for_keyframes():
    loaded = []

    def loader(i):
        def load():
            loaded.append(i)
            return make_frame(i)

        return load

    from livepose.core.scheduler import LazyFrame

    s = _session(bundle_size=2)
    for t in range(7):
        s.add_frame(LazyFrame(t, loader(t)), pose_at(0.04 * t))
        s.step()
    assert loaded == [0, 3, 6] == s.keyframes
    assert s.reconstruction.calls == [("+", 0, (0, 3))]
    bad = LazyFrame(9, lambda: make_frame(8))
    s.add_frame(bad, pose_at(5.0))
    with pytest.raises(ValueError, match="LazyFrame 9"):
        s.step()


class _Clock:
    """A fake perf_counter that the fake method advances by 1 s per frame it touches."""

    now = 0.0

    def __call__(self):
        return self.now


def test_latency_is_the_method_work_per_event(monkeypatch):
    import livepose.core.scheduler.session as session_module
    from scheduler_helpers import CountDeintegrator, CountIntegrator

    clock = _Clock()
    monkeypatch.setattr(session_module.time, "perf_counter", clock)

    class SlowPlus(CountIntegrator):
        def integrate(self, rec, bundle):
            super().integrate(rec, bundle)
            clock.now += len(bundle)

    class SlowMinus(CountDeintegrator):
        def deintegrate(self, rec, bundle):
            super().deintegrate(rec, bundle)
            clock.now += len(bundle)

    def latencies(strategy):
        parts = count_parts()
        parts.integrator, parts.deintegrator = SlowPlus(), SlowMinus()
        s = OnlineSession(parts, strategy, {"bundle_size": 2, "update_threshold_m": 0.3})
        moved = {0: pose_at(0.0, y=1), 2: pose_at(0.4, y=1)}  # bundles 0 and 1 cross at step 5
        events = _feed(s, [pose_at(0.2 * i) for i in range(6)], {5: moved})
        return [(e.kind, e.bundle_id, e.latency_ms) for evs in events for e in evs]

    # a new bundle of 2 frames costs 2 s; a de- plus re-integration 4 s
    assert latencies("deintegrate") == [("new", 0, 2000.0), ("new", 1, 2000.0), ("new", 2, 2000.0), ("update", 0, 4000.0), ("update", 1, 4000.0)]
    # from_scratch rebuilds all 3 bundles (6 s) once; both updates wait for all of it
    assert latencies("from_scratch")[-2:] == [("update", 0, 6000.0), ("update", 1, 6000.0)]
    assert latencies("no_updates")[-2:] == [("skipped", 0, 0.0), ("skipped", 1, 0.0)]
