"""``posestream=slam``: loop closure on a synthetic square, the issuing rules, online stepping,
the cache, bad input (no depth, zero depth, a blank wall), and the hololens sample."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.posestream.ops import stream_stats
from livepose.core.posestream.slam.geometry import relative_motion
from livepose.core.posestream.slam.settings import SlamSettings, settings_from_config
from livepose.core.posestream.slam.stream import SlamStream, make_slam
from livepose.core.posestream.accuracy import ate_rmse, first_estimates, final_estimates, trajectory_summary
from slam_scenes import SquareRoom, Wrapped, sensor_noise, textureless, without_depth, zero_depth

pytestmark = pytest.mark.usefixtures("keep_logging")


def _finite(p: np.ndarray) -> bool:
    return bool(np.isfinite(p).all())


@pytest.fixture(scope="module")
def square():
    """90 frames round a square (a little more than one lap), with sensor-like depth noise, computed once."""
    dataset = Wrapped(SquareRoom(n_frames=90), sensor_noise)
    stream = SlamStream(dataset, SlamSettings(), cache_dir=None)
    return dataset, stream, stream.run()


def test_square_loop_is_closed_and_its_drift_removed(square):
    dataset, stream, full = square
    gt = dataset.gt_poses
    summary = trajectory_summary(full, gt)
    assert stream.meta["n_loops"] >= 1 and stream.meta["n_lost"] == 0
    assert summary["ate_initial_m"] > 0.025  # tracking alone drifts ...
    assert summary["ate_final_m"] < 0.5 * summary["ate_initial_m"]  # ... the loop closure removes most of it
    # the end of the lap, seen again at the start, is where the drift was largest
    first, final = first_estimates(full, len(dataset)), final_estimates(full, len(dataset))
    end = slice(75, 90)
    assert ate_rmse(final[end], gt[end])[0] < ate_rmse(first[end], gt[end])[0]
    assert np.allclose(final[0], gt[0])  # the anchor


def test_issuing_rules(square):
    dataset, stream, full = square
    n = len(dataset)
    s = stream.settings
    assert np.all(full.frame <= full.issued)  # causal
    own = full.issued == full.frame
    assert np.array_equal(np.unique(full.frame[own]), np.arange(n))  # complete: every frame at its own step
    for f in range(n):  # the first estimate of every frame is the one issued at its own step
        assert full.issued[np.flatnonzero(full.frame == f)[0]] == f
    assert np.array_equal(np.unique(full.issued), np.arange(n))  # one event per step (its own frame)
    # a re-issue happens only when the pose moved by more than the threshold ...
    for f in range(n):
        k = np.flatnonzero(full.frame == f)
        for a, b in zip(k[:-1], k[1:]):
            if not _finite(full.poses[a]):
                continue  # lost, then recovered: always re-issued
            dt, dr = relative_motion(full.poses[a], full.poses[b])
            assert dt > s.reissue_m or dr > s.reissue_deg, (f, dt, dr)
    # ... and every frame's last estimate is within the threshold of the SLAM's final pose
    for f in range(n):
        dt, dr = relative_motion(final_estimates(full, n)[f], stream.system.pose(f))
        assert dt <= s.reissue_m + 1e-9 and dr <= s.reissue_deg + 1e-6
    st = stream_stats(full)
    assert st["frac_updated"] > 0.3 and st["n_update_events"] >= 2


def test_reissue_threshold_decides_the_updates():
    dataset = SquareRoom(n_frames=34)
    counts = {}
    for m, deg in ((1e-4, 1e-3), (100.0, 180.0)):
        full = SlamStream(dataset, SlamSettings(reissue_m=m, reissue_deg=deg), None).run()
        assert np.isfinite(full.poses).all()  # nothing lost here, so nothing is re-issued for that reason
        counts[m] = int((full.issued > full.frame).sum())
    assert counts[100.0] == 0  # nothing moves by 100 m: only the own estimates
    assert counts[1e-4] >= 20  # the chunks' refinements move most frames by more than 0.1 mm


def test_online_steps_read_only_the_frames_so_far():
    dataset = Wrapped(SquareRoom(n_frames=16))
    stream = SlamStream(dataset, SlamSettings(), None)
    for t in range(12):
        est = stream.step(t)
        assert max(dataset.read) == t and t in est
        assert all(f <= t for f in est)
    reads = len(dataset.read)
    assert stream.step(5) is stream.step(5)  # an earlier step replays, nothing is read again
    assert len(dataset.read) == reads
    fresh = Wrapped(SquareRoom(n_frames=16))
    later = SlamStream(fresh, SlamSettings(), None)
    later.step(7)  # asking for step 7 first computes 0..7 in order (a resumed run)
    assert fresh.read == list(range(8))
    with pytest.raises(IndexError):
        stream.step(16)


def test_ground_truth_is_read_for_the_anchor_only():
    base = SquareRoom(n_frames=24)
    gt = base.gt_poses
    garbage = np.tile(np.eye(4), (24, 1, 1))
    garbage[:, :3, 3] = np.random.default_rng(0).normal(0, 5, (24, 3))
    garbage[0] = gt[0]
    # dense odometry off: Open3D's multi-threaded reductions differ in the last digits from run to run
    a = SlamStream(base, SlamSettings(dense=False), None).run()
    b = SlamStream(Wrapped(base, gt=garbage), SlamSettings(dense=False), None).run()
    assert np.array_equal(a.issued, b.issued) and np.array_equal(a.frame, b.frame)
    assert np.array_equal(a.poses, b.poses, equal_nan=True)
    ident = SlamStream(base, SlamSettings(anchor="identity"), None)
    assert np.allclose(ident.step(0)[0], np.eye(4))
    no_gt0 = gt.copy()
    no_gt0[0] = np.nan
    with pytest.raises(ConfigError, match="anchor=gt_first_frame.*no valid ground-truth pose for frame 0.*anchor=identity"):
        make_slam({"name": "slam", "cache": False}, Wrapped(base, gt=no_gt0))


def test_lost_frames_are_non_finite_and_recovered_later():
    """The camera jumps to the far side of the room at frame 12: no frame overlaps the map, so
    frames 12.. are lost until a new map segment starts at the ``reinit_after``-th lost frame;
    the frames lost meanwhile register to it and are re-issued, with finite poses."""
    base = SquareRoom(n_frames=90)
    order = list(range(12)) + list(range(50, 70))
    dataset = _Sequence(base, order)
    stream = SlamStream(dataset, SlamSettings(reinit_after=4), None)
    full = stream.run()
    first = first_estimates(full, len(order))
    assert all(_finite(first[t]) for t in range(12))
    lost = [t for t in range(12, 16)]
    assert not any(_finite(first[t]) for t in lost[:3])  # issued as lost at their own step
    assert stream.meta["n_reinit"] == 1
    final = final_estimates(full, len(order))
    recovered = [t for t in lost[:3] if _finite(final[t])]
    assert recovered, "no lost frame was re-issued with a pose"
    for t in recovered:
        k = np.flatnonzero((full.frame == t) & np.isfinite(full.poses).all(axis=(1, 2)))
        assert full.issued[k[0]] > t  # re-issued later
    assert all(_finite(final[t]) for t in range(15, len(order)))


def _renumber(frame, index):
    frame.index = index
    return frame


class _Sequence(Wrapped):
    """Frames of ``base`` in a given order (a jump cut)."""

    def __init__(self, base, order):
        super().__init__(base)
        self.order = list(order)
        self.scene = base.scene + "-cut"

    def __len__(self) -> int:
        return len(self.order)

    def frame(self, index):
        return _renumber(self.base.frame(self.order[index]), index)

    @property
    def gt_poses(self):
        return self.base.gt_poses[self.order]


@pytest.mark.parametrize("change, what", [(zero_depth, "depth all zero"), (textureless, "a blank wall")])
def test_unusable_frames_give_a_lost_stream(change, what):
    dataset = Wrapped(SquareRoom(n_frames=8), change)
    stream = make_slam({"name": "slam", "cache": False}, dataset)
    full = stream.run()
    assert len(full) == 8 and np.array_equal(full.issued, full.frame)  # one lost estimate per frame, no updates
    assert not np.isfinite(full.poses[:, :3, :]).any(), what
    assert stream.meta["n_lost"] == 8 and stream.meta["n_keyframes"] == 0


def test_a_dataset_without_depth_is_a_clear_error():
    base = SquareRoom(n_frames=4)
    with pytest.raises(ConfigError, match="posestream=slam needs depth images, but dataset .* has none"):
        make_slam({"name": "slam", "cache": False}, Wrapped(base, without_depth, has_depth=False))
    lying = make_slam({"name": "slam", "cache": False}, Wrapped(base, without_depth))  # says it has depth, has none
    with pytest.raises(DataFormatError, match="frame 0 .* has no depth image"):
        lying.step(0)


@pytest.mark.parametrize("key, value, match", [
    ("anchor", "gt", "posestream.anchor: expected one of"),
    ("chunk_size", 1, "posestream.chunk_size: expected an integer >= 2"),
    ("n_features", "many", "posestream.n_features: expected an integer"),
    ("dense", "yes", "posestream.dense: expected true or false"),
    ("reissue_m", -1.0, "posestream.reissue_m: expected a number >= 0"),
    ("ransac_threshold_m", float("nan"), "posestream.ransac_threshold_m: expected a finite number"),
    ("depth_min_m", 9.0, "depth_min_m .* must be below posestream.depth_max_m"),
    ("cache", "sometimes", "posestream.cache: expected true or false"),
    ("chunk_sise", 11, "unknown keys \\['chunk_sise'\\]"),
    ("n_features", 10**9, "posestream.n_features: expected at most 100000"),
    ("local_pairs", True, "posestream.local_pairs: expected an integer"),
])
def test_bad_settings_are_named(key, value, match):
    with pytest.raises(ConfigError, match=match):
        make_slam({"name": "slam", "cache": False, key: value}, SquareRoom(n_frames=4))


def test_missing_opencv_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "cv2", None)  # import cv2 now raises ImportError
    with pytest.raises(ConfigError, match=r"needs OpenCV.*pip install 'livepose\[slam\]'"):
        make_slam({"name": "slam", "cache": False}, SquareRoom(n_frames=4))


def test_settings_defaults_match_the_config_file():
    from livepose.core.config import compose

    cfg = compose("posestream_cli", ["posestream=slam"])
    node = {k: v for k, v in dict(cfg.posestream).items() if k not in ("name", "cache", "cache_dir")}
    assert settings_from_config(node) == SlamSettings()


# ----------------------------------------------------------------------------- the cache


def test_cache_replays_the_identical_stream_without_reading_frames(tmp_path):
    base = SquareRoom(n_frames=20)
    first = make_slam({"name": "slam", "cache_dir": str(tmp_path)}, base)
    computed = first.run()
    assert first.meta["cache"] == "computed"
    files = list(tmp_path.glob("*.npz"))
    assert len(files) == 1
    again = SlamStream(base, SlamSettings(), tmp_path)
    assert again.replaying and again.meta["cache"] == "hit"
    for t in range(20):  # step for step, the same estimates at the same steps
        a, b = first.step(t), again.step(t)
        assert list(a) == list(b) and all(np.array_equal(a[f], b[f], equal_nan=True) for f in a)
    assert again.meta["ms_per_frame"] == first.meta["ms_per_frame"]
    # other settings: another key, another file
    other = SlamStream(base, SlamSettings(reissue_m=0.02), tmp_path)
    assert not other.replaying
    assert np.array_equal(computed.poses, again.run().poses, equal_nan=True)
    assert np.array_equal(computed.issued, again.run().issued)


def test_a_damaged_or_hostile_cache_file_is_ignored(tmp_path, caplog):
    from livepose.core.posestream.slam.cache import _key_text

    base = SquareRoom(n_frames=6)
    stream = SlamStream(base, SlamSettings(dense=False), tmp_path)  # deterministic: recomputed == stored
    path = stream.cache_file
    reference = stream.run()
    hostile = {  # the right key, but arrays that only pickle can load (pickle can run code): never loaded
        "key": np.array(_key_text(stream._key)), "meta": np.array("{}"),
        "issued": np.array([object()], dtype=object), "frame": np.zeros(1, np.int64), "poses": np.zeros((1, 4, 4)),
    }
    for damage in ("garbage", "pickle", "out of order"):
        if damage == "garbage":
            path.write_bytes(b"not an npz at all")
        elif damage == "pickle":
            np.savez(path, **hostile)
        else:
            with np.load(path, allow_pickle=False) as z:
                arrays = dict(z)
            arrays["frame"] = arrays["frame"][::-1].copy()  # frames issued before they exist
            np.savez(path, **arrays)
        caplog.clear()
        again = SlamStream(base, SlamSettings(dense=False), tmp_path)
        assert not again.replaying, damage
        assert "computing the stream again" in caplog.text
        assert np.array_equal(again.run().poses, reference.poses, equal_nan=True)  # recomputed, the file replaced
        assert SlamStream(base, SlamSettings(dense=False), tmp_path).replaying
