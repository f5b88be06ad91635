"""``posestream=slam`` from the command line: inside ``livepose run`` (online), ``posestream write``,
``bench slam``, and the must-show figures on the hololens sample."""

from __future__ import annotations

import json

import numpy as np
import pytest

from livepose.core.cli import main
from livepose.core.config import compose
from livepose.core.posestream import read_posestream
from livepose.core.posestream.slam.stream import SlamStream
from livepose.core.runner import run_online

pytestmark = pytest.mark.usefixtures("keep_logging")

#: a short, slow walk (a tenth of a lap in 30 frames) at 160 x 120
SHORT = ["dataset.n_frames=30", "dataset.loops=0.1", "dataset.height=120", "dataset.width=160"]
#: no evaluation (its live ground truth costs more than the run here); bundles of 3 keyframes, updated at 1 cm
TINY_RUN = ["method.voxel_size=0.08", "eval.enabled=false", "filter.bundle_size=3", "filter.update_threshold_m=0.01"]


def test_run_sees_each_estimate_when_it_is_issued(tmp_path, monkeypatch):
    from livepose.core.scheduler.session import OnlineSession

    computed: list[int] = []
    streams: list[SlamStream] = []
    original = SlamStream._compute

    def recording(self, t):
        if not self.replaying:
            computed.append(t)
        if self not in streams:
            streams.append(self)
        return original(self, t)

    monkeypatch.setattr(SlamStream, "_compute", recording)
    received: dict[int, dict] = {}  # what the scheduler was handed at each step: own estimate + updates
    add, update = OnlineSession.add_frame, OnlineSession.update_poses

    def add_frame(self, frame, pose):
        received[frame.index] = {frame.index: pose}
        return add(self, frame, pose)

    def update_poses(self, poses):
        received[max(received)].update(poses)
        return update(self, poses)

    monkeypatch.setattr(OnlineSession, "add_frame", add_frame)
    monkeypatch.setattr(OnlineSession, "update_poses", update_poses)
    seen = []

    def on_step(t, events):
        # the SLAM has computed exactly the steps up to the current one: nothing ahead of the frames
        assert computed == list(range(t + 1))
        seen.append(t)

    cfg = compose("run", ["posestream=slam", f"posestream.cache_dir={tmp_path / 'cache'}", "strategy=deintegrate",
                          *SHORT, *TINY_RUN])
    metrics = run_online(cfg, tmp_path / "run", on_step=on_step)
    assert seen == list(range(30))
    assert metrics["posestream"] == "slam" and metrics["n_frames"] == 30 and metrics["n_bundles_new"] >= 2
    # at every step the scheduler got exactly what the SLAM issued then: its own estimate and the re-issues
    (stream,) = streams
    assert not stream.replaying
    n_updates = 0
    for t in range(30):
        issued = stream.step(t)
        assert sorted(received[t]) == sorted(issued)
        assert all(np.array_equal(np.asarray(received[t][f], float), issued[f], equal_nan=True) for f in issued)
        n_updates += len(issued) - 1
    assert n_updates > 0
    # a second run replays the stored stream: the SLAM computes nothing
    computed.clear()
    again = compose("run", ["posestream=slam", f"posestream.cache_dir={tmp_path / 'cache'}", "strategy=no_updates",
                            *SHORT, *TINY_RUN])
    seen.clear()
    run_online(again, tmp_path / "run2", on_step=lambda t, e: seen.append(t))
    assert seen == list(range(30)) and computed == [] and streams[-1].replaying


def test_posestream_write_slam(tmp_path, capsys):
    out = tmp_path / "slam.txt"
    rc = main(["posestream", "write", "posestream=slam", "dataset.n_frames=24", *SHORT[1:],
               f"posestream.cache_dir={tmp_path / 'cache'}", f"posestream.out={out}"])
    assert rc == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out.strip().splitlines()[-1])
    for key in ("ms_per_frame", "ate_initial_m", "ate_final_m", "frac_updated", "n_loops", "n_lost", "n_frames"):
        assert key in summary, key
    assert summary["n_frames"] == 24 and summary["ms_per_frame"] > 0 and summary["cache"] == "computed"
    assert summary["ate_final_m"] < 0.05
    assert "frame/s" in captured.err and "loops=" in captured.err  # the progress bar
    stream = read_posestream(out)
    assert stream.n_frames == 24 and np.array_equal(np.unique(stream.frame[stream.issued == stream.frame]), np.arange(24))
    header = out.read_text().splitlines()[:4]
    assert any('"name": "slam"' in line for line in header)
    # the same command again replays the cache: the same file
    out2 = tmp_path / "again.txt"
    main(["posestream", "write", "posestream=slam", "dataset.n_frames=24", *SHORT[1:],
          f"posestream.cache_dir={tmp_path / 'cache'}", f"posestream.out={out2}"])
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["cache"] == "hit"
    assert out2.read_text() == out.read_text()


def test_simulate_is_an_alias_of_write(tmp_path, capsys):
    for sub in ("write", "simulate"):
        assert main(["posestream", sub, "posestream=static", "dataset.n_frames=12", f"posestream.out={tmp_path / sub}"]) == 0
        st = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert st["ate_final_m"] == pytest.approx(0.0, abs=1e-9)  # ground truth against itself
    assert (tmp_path / "write").read_text() == (tmp_path / "simulate").read_text()


def test_slam_errors_from_the_command_line(tmp_path, capsys):
    assert main(["posestream", "write", "posestream=slam", "posestream.chunk_size=1", *SHORT,
                 f"posestream.out={tmp_path / 'x.txt'}"]) == 1
    assert "posestream.chunk_size: expected an integer >= 2" in capsys.readouterr().err
    assert main(["bench", "slam", "posestream=static"]) == 1
    assert "bench slam times posestream=slam" in capsys.readouterr().err


def test_bench_slam(capsys):
    rc = main(["bench", "slam", "dataset=synthetic", "dataset.n_frames=20", *SHORT[1:]])
    assert rc == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["bench"] == "slam" and res["n_frames"] == 20
    for key in ("ms_per_frame", "ms_per_frame_read", "cpu_ms_per_frame", "ate_initial_m", "ate_final_m", "frac_updated",
                "n_loops", "load_avg_1m"):
        assert key in res, key
    assert res["ms_per_frame"] > 0 and res["ate_final_m"] < 0.05


@pytest.mark.slow
@pytest.mark.shared
def test_hololens_must_show(hololens_dir):
    """The issue's figures on the real sample: final ATE <= 0.15 m and no worse than the
    initial estimates', every frame's first estimate at its own frame, no frame missing."""
    from livepose.core.datasets.dvmvs import DVMVSDataset
    from livepose.core.posestream.slam.settings import SlamSettings
    from livepose.core.posestream.accuracy import trajectory_summary

    dataset = DVMVSDataset(hololens_dir)
    stream = SlamStream(dataset, SlamSettings(), cache_dir=None)
    full = stream.run()
    n = len(dataset)
    summary = trajectory_summary(full, dataset.gt_poses)
    assert summary["ate_final_m"] <= 0.15
    assert summary["ate_final_m"] <= summary["ate_initial_m"]
    own = full.issued == full.frame
    assert np.array_equal(np.unique(full.frame[own]), np.arange(n))
    assert all(full.issued[np.flatnonzero(full.frame == f)[0]] == f for f in range(n))
    assert summary["frac_valid_final"] == 1.0 and summary["ate_frames_final"] == n  # no frame missing
    assert stream.meta["n_loops"] >= 1
