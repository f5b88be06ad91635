"""OnlineSession: save / load mid-way continues exactly; strategies come from plugins."""

from __future__ import annotations

import numpy as np
import pytest

from livepose import StrategySpec, hookimpl
from livepose.core import plugins
from livepose.core.errors import ConfigError, DataFormatError, UnknownNameError
from livepose.core.scheduler import OnlineSession, Strategy
from scheduler_helpers import count_parts, make_frame
from test_scheduler import _feed, _random_walk


@pytest.mark.parametrize("strategy", ["deintegrate", "reintegrate", "from_scratch", "no_updates"])
def test_save_load_midway_continues_like_an_uninterrupted_session(tmp_path, strategy):
    poses, updates = _random_walk(seed=3)
    filt = {"bundle_size": 3, "update_threshold_m": 0.3, "max_updates_per_step": 1}

    whole = OnlineSession(count_parts(), strategy, filt)
    whole_events = _feed(whole, poses, updates)

    first = OnlineSession(count_parts(), strategy, filt)
    cut = 23
    first_events = _feed(first, poses[:cut], updates)
    path = first.save(tmp_path / "session.ckpt")
    del first

    resumed = OnlineSession(count_parts(), strategy, filt).load(path)
    rest = []
    for t in range(cut, len(poses)):
        resumed.add_frame(make_frame(t), poses[t])
        resumed.update_poses(updates.get(t, {}))
        rest.append(resumed.step())

    def key(evs):
        return [[(e.t, e.kind, e.bundle_id, e.frames, round(e.update_distance, 12), e.meta) for e in s] for s in evs]

    assert key(first_events + rest) == key(whole_events)
    assert resumed.reconstruction.counts == whole.reconstruction.counts
    assert resumed.counts == whole.counts
    np.testing.assert_array_equal(resumed.current_poses(), whole.current_poses())
    if strategy == "deintegrate":
        assert any(e.kind == "update" for evs in rest for e in evs)  # de-integration worked after the resume


def test_load_refuses_another_strategy_filter_or_file(tmp_path):
    s = OnlineSession(count_parts(), "deintegrate", {"bundle_size": 2})
    path = s.save(tmp_path / "a.ckpt")
    with pytest.raises(ConfigError, match="strategy=deintegrate.*strategy=reintegrate"):
        OnlineSession(count_parts(), "reintegrate", {"bundle_size": 2}).load(path)
    with pytest.raises(ConfigError, match="filter"):
        OnlineSession(count_parts(), "deintegrate", {"bundle_size": 3}).load(path)
    with pytest.raises(DataFormatError, match="not found"):
        s.load(tmp_path / "missing.ckpt")
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(DataFormatError, match="bad.ckpt"):
        s.load(bad)


class EveryOther(Strategy):
    """A plugin's strategy: applies only updates of even bundles."""

    name = "even_only"

    def apply_updates(self, ctx, updates):
        for u in updates:
            if u.bundle_id % 2 == 0:
                ctx.deintegrate(u.stale)
                ctx.integrate(u.current)


class StrategyPlugin:
    @hookimpl
    def register_strategies(self):
        return [StrategySpec(name="even_only", description="test", factory=lambda cfg: EveryOther())]


def test_a_plugin_adds_a_strategy():
    with pytest.raises(UnknownNameError, match="unknown strategy 'even_only'; installed strateg.*: .*deintegrate"):
        OnlineSession(count_parts(), "even_only", {})
    plugins.register_plugin(StrategyPlugin(), name="strategy-plugin")
    s = OnlineSession(count_parts(), "even_only", {"bundle_size": 2, "update_threshold_m": 0.2})
    assert s.strategy.name == "even_only"
    assert {"no_updates", "reintegrate", "deintegrate", "from_scratch", "even_only"} <= set(plugins.registry("strategy"))
    poses, updates = _random_walk(seed=2)
    _feed(s, poses, updates)
    removed = {b for op, b, _ in s.reconstruction.calls if op == "-"}
    assert removed and all(b % 2 == 0 for b in removed)
    assert s.counts["update"] > len(removed)  # odd bundles' updates were issued but left alone


def test_new_bundles_carry_the_lost_runs_before_their_views_across_a_resume(tmp_path):
    """Lost frames never become keyframes; the longest run of them before a keyframe reaches the method."""
    parts = count_parts()
    seen: dict[int, dict] = {}
    integrate = parts.integrator.integrate

    def recording(rec, bundle):
        seen.setdefault(bundle.bundle_id, dict(bundle.meta))
        integrate(rec, bundle)

    parts.integrator.integrate = recording

    def pose(x: float) -> np.ndarray:
        p = np.eye(4)
        p[0, 3] = x
        return p

    # frames 0-3 valid, 4-8 lost (5), 9 valid, 10-11 lost (2), 12 valid, then valid
    stream = [pose(0.2 * t) if t not in (4, 5, 6, 7, 8, 10, 11) else None for t in range(16)]
    filt = {"bundle_size": 2, "update_threshold_m": 10.0}
    session = OnlineSession(parts, "deintegrate", filt)
    for t in range(8):
        session.add_frame(make_frame(t), stream[t])
        session.step()
    session.save(tmp_path / "s.ckpt")
    resumed_parts = count_parts()
    resumed_parts.integrator.integrate = lambda rec, b: (seen.setdefault(b.bundle_id, dict(b.meta)), None)[1]
    resumed = OnlineSession(resumed_parts, "deintegrate", filt).load(tmp_path / "s.ckpt")
    for t in range(8, 16):
        resumed.add_frame(make_frame(t), stream[t])
        resumed.step()
    by_view = {}
    for meta in seen.values():
        by_view.update(meta.get("lost_frames_before", {}))
    assert by_view == {9: 5, 12: 2}
