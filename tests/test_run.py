"""`livepose run`: error messages, the four-strategy multirun, kill-and-resume."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from livepose.core import cli
from livepose.core.config import compose
from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.runner import CHECKPOINT_FILE, run_online

#: tiny end-to-end settings: a short synthetic sequence (80 frames, one lap and a quarter, so the
#: simulated SLAM closes its loop at t=69 and updates two bundles there), small frames,
#: coarse voxels, sparse evaluation
TINY = ["dataset.n_frames=80", "dataset.height=120", "dataset.width=160", "method.voxel_size=0.08",
        "eval.stride=8", "eval.trim=false", "eval.workers=1"]
# timings, and the volume's allocated capacity (load_state_dict allocates only what is used)
TIMING_KEYS = {"wall_s", "recon_s", "eval_s", "latency_new_ms", "latency_update_ms", "memory_bytes"}


pytestmark = pytest.mark.usefixtures("keep_logging")


def test_unknown_method_lists_the_installed_ones(capsys):
    assert cli.main(["run", "method=nosuchmethod"]) == 1
    err = capsys.readouterr().err
    assert "unknown method 'nosuchmethod'" in err and "rgbd" in err


def test_unknown_strategy_in_a_sweep_lists_the_installed_ones(capsys):
    assert cli.main(["run", "-m", "strategy=deintegrate,bogus"]) == 1
    err = capsys.readouterr().err
    assert "unknown strategy 'bogus'" in err and "from_scratch" in err


def test_bad_run_settings_are_named(tmp_path):
    with pytest.raises(ConfigError, match="max_frames: expected an integer >= 1 or null, got 0"):
        run_online(compose("run", ["max_frames=0"]), tmp_path)
    with pytest.raises(DataFormatError, match="resume=.*no session checkpoint"):
        run_online(compose("run", ["max_frames=5", f"resume={tmp_path / 'nothing'}"]), tmp_path)
    with pytest.raises(ConfigError, match="filter: unknown setting"):
        run_online(compose("run", ["max_frames=5", "+filter.bundel_size=3"]), tmp_path)


def _read_events(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


@pytest.mark.slow
def test_multirun_of_the_four_strategies(tmp_path, capsys):
    sweep = tmp_path / "sweep"
    rc = cli.main(
        ["run", "-m", "strategy=no_updates,reintegrate,deintegrate,from_scratch", f"hydra.sweep.dir={sweep}",
         "hydra.sweep.subdir=${strategy.name}", *TINY]
    )
    assert rc == 0
    runs = {d.name: json.loads((d / "metrics.json").read_text()) for d in sweep.iterdir() if (d / "metrics.json").exists()}
    assert sorted(runs) == ["deintegrate", "from_scratch", "no_updates", "reintegrate"]
    events = {name: _read_events(sweep / name / "events.jsonl") for name in runs}
    for name, m in runs.items():
        assert m["strategy"] == name and m["method"] == "rgbd" and m["n_frames"] == 80
        assert m["method_stats"] == {}  # rgbd gathers none
        for key in ("acc", "comp", "chamfer", "prec", "recall", "fscore", "n_keyframes", "n_bundles_new", "n_checkpoints", "memory_bytes"):
            assert m[key] is not None, (name, key)
        for e in events[name]:
            assert {"t", "kind", "bundle_id", "frames", "update_distance", "latency_ms"} <= set(e)
        lines = (sweep / name / "checkpoints.csv").read_text().splitlines()
        assert len(lines) == m["n_checkpoints"] + 1
    # the filter decides the same for every strategy; no_updates logs its updates as skipped
    assert runs["deintegrate"]["n_bundles_update"] > 0, "the simulated stream issued no update"
    sequence = {name: [(e["t"], e["bundle_id"]) for e in ev if e["kind"] != "new"] for name, ev in events.items()}
    assert sequence["deintegrate"] == sequence["from_scratch"] == sequence["reintegrate"] == sequence["no_updates"]
    assert runs["no_updates"]["n_bundles_update"] == 0 and runs["no_updates"]["n_skipped"] == runs["deintegrate"]["n_bundles_update"]
    assert runs["no_updates"]["latency_update_ms"] is None
    # ... so every strategy is scored at the same checkpoints (ignored updates count for no_updates)
    steps = {name: [line.split(",")[0] for line in (sweep / name / "checkpoints.csv").read_text().splitlines()[1:]] for name in runs}
    assert steps["no_updates"] == steps["reintegrate"] == steps["deintegrate"] == steps["from_scratch"]
    assert "De-integration" in capsys.readouterr().out


@pytest.mark.slow
def test_a_killed_run_resumes_to_the_same_metrics(tmp_path):
    overrides = ["strategy=deintegrate", *TINY]
    whole = run_online(compose("run", overrides), tmp_path / "whole")

    class Killed(Exception):
        pass

    def kill_at_70(t, events):
        if t == 70:
            raise Killed

    cut = tmp_path / "cut"
    with pytest.raises(Killed):
        run_online(compose("run", [*overrides, "checkpoint_every=20"]), cut, on_step=kill_at_70)
    assert (cut / CHECKPOINT_FILE).is_file() and not (cut / "metrics.json").exists()
    resumed = run_online(compose("run", [*overrides, "checkpoint_every=20", f"resume={cut}"]), cut)

    assert whole["n_bundles_update"] > 0
    assert {k: v for k, v in resumed.items() if k not in TIMING_KEYS} == {k: v for k, v in whole.items() if k not in TIMING_KEYS}

    def strip(events):
        return [{k: v for k, v in e.items() if k != "latency_ms"} for e in events]

    resumed_events = _read_events(cut / "events.jsonl")
    assert strip(resumed_events) == strip(_read_events(tmp_path / "whole" / "events.jsonl"))
    assert any(e["kind"] == "update" and e["t"] >= 60 for e in resumed_events)  # de-integration after the resume
    with pytest.raises(ConfigError, match="other settings for \\[.strategy.name.\\]"):
        run_online(compose("run", [*TINY, "strategy=reintegrate", f"resume={cut}"]), tmp_path / "other")


@pytest.mark.slow
def test_demo_prints_the_three_strategy_table(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # the demo writes outputs/demo/<time>/<strategy> under the cwd
    assert cli.main(["demo", *TINY]) == 0
    out = capsys.readouterr().out
    table = out[out.index("livepose demo:"):]
    for label in ("No updates", "Re-integration", "De-integration"):
        assert label in table
    assert "From scratch" not in table
    (demo_dir,) = (tmp_path / "outputs" / "demo").iterdir()
    assert sorted(p.name for p in demo_dir.iterdir() if p.is_dir()) == ["deintegrate", "no_updates", "reintegrate"]
