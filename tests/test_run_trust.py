"""`livepose run` cannot destroy, mix or invent results (issue 16, items 2, 3, 4, 7, 9, 10; issue 18; issue 20).

A tiny synthetic run (40 frames of 60x80, coarse voxels) takes a few seconds; the folder
rules are checked on it: a finished identical run is skipped, another one is refused
naming the differing keys, overwrite replaces atomically, an unfinished or foreign folder
is refused; metrics.json carries its provenance; an empty ground truth is never scored.
"""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import numpy as np
import pytest

from livepose.core import cli
from livepose.core.callbacks import RunCallback
from livepose.core.config import compose
from livepose.core.errors import ConfigError, DataFormatError, OutputError
from livepose.core.runner import CHECKPOINT_FILE, STAGING_DIR, run_online, run_settings

pytestmark = pytest.mark.usefixtures("keep_logging")

TINY = ["dataset.n_frames=40", "dataset.height=60", "dataset.width=80", "method.voxel_size=0.08", "eval.stride=8",
        "eval.trim=false", "save_meshes=false"]


def _cfg(*extra: str):
    return compose("run", [*TINY, *extra])


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """One finished tiny run (its folder is copied by the tests that change it)."""
    out = tmp_path_factory.mktemp("finished") / "run"
    run_online(_cfg(), out)
    return out


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


# ----------------------------------------------------------------------------- items 3, 4 and the resumable sweep


def test_a_finished_identical_run_is_skipped_and_left_untouched(finished, tmp_path, caplog):
    out = _copy(finished, tmp_path / "run")
    (out / ".hydra").mkdir()  # hydra writes these before the task runs: they do not count
    (out / "livepose.log").write_text("hydra's log\n")
    before = _snapshot(out)
    with caplog.at_level("INFO", logger="livepose.run"):
        m = run_online(_cfg("checkpoint_every=5", "eval.workers=2"), out)  # settings that do not shape results
    assert m["skipped"] is True and m["fscore"] == json.loads(before["metrics.json"])["fscore"]
    assert _snapshot(out) == before
    assert "skipped" in caplog.text


def test_a_finished_run_whose_numbers_were_written_otherwise_is_the_same_run(finished, tmp_path):
    """3 and 3.0 (a config that became typed) are the same setting: skipped, not refused with no key named."""
    out = _copy(finished, tmp_path / "run")
    metrics = json.loads((out / "metrics.json").read_text())
    inputs = metrics["fingerprint_inputs"]
    key = next(k for k, v in inputs.items() if isinstance(v, float) and v.is_integer())
    inputs[key] = int(inputs[key])
    metrics["fingerprint"] = "sha256:" + "0" * 64  # as an older livepose would have hashed it
    (out / "metrics.json").write_text(json.dumps(metrics))
    assert run_online(_cfg(), out)["skipped"] is True


def test_a_finished_other_run_is_refused_naming_the_keys_and_overwrite_replaces_it(finished, tmp_path):
    out = _copy(finished, tmp_path / "run")
    before = _snapshot(out)
    with pytest.raises(ConfigError, match=r"finished result of other settings for \['filter.update_threshold_m'\]: "
                                          r"filter.update_threshold_m: saved 0.45, now 0.3.*overwrite=true"):
        run_online(_cfg("filter.update_threshold_m=0.3"), out)
    assert _snapshot(out) == before

    class Boom(Exception):
        pass

    def boom(t, events):
        if t == 30:
            raise Boom

    with pytest.raises(Boom):  # an overwrite that dies half-way leaves the old result whole
        run_online(_cfg("filter.update_threshold_m=0.3", "overwrite=true"), out, on_step=boom)
    assert _snapshot(out) == before and (out / STAGING_DIR).is_dir()
    m = run_online(_cfg("filter.update_threshold_m=0.3", "overwrite=true"), out)
    assert json.loads((out / "metrics.json").read_text())["fingerprint"] == m["fingerprint"] != json.loads(before["metrics.json"])["fingerprint"]
    assert not (out / STAGING_DIR).exists()
    assert len((out / "checkpoints.csv").read_text().splitlines()) == m["n_checkpoints"] + 1


def test_an_unfinished_or_foreign_folder_is_refused_before_anything_is_read(tmp_path):
    killed = tmp_path / "killed"
    killed.mkdir()
    (killed / "events.jsonl").write_text('{"t": 0, "kind": "new"}\n')
    with pytest.raises(ConfigError, match=r"killed: holds an unfinished run .* resume=.*overwrite=true"):
        run_online(_cfg("dataset.n_frames=1"), killed)  # n_frames=1 would fail if the dataset were opened
    assert (killed / "events.jsonl").read_text() == '{"t": 0, "kind": "new"}\n'
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match=r"foreign: the output folder is not empty and holds no livepose run"):
        run_online(_cfg("dataset.n_frames=1"), foreign)
    with pytest.raises(OutputError, match=r"a file is in the way"):
        run_online(_cfg(), foreign / "notes.txt")


def test_writes_that_fail_name_the_file_and_never_truncate_the_previous_result(finished, tmp_path, monkeypatch):
    out = _copy(finished, tmp_path / "run")
    before = _snapshot(out)
    real_replace = os.replace

    def disk_full(src, dst, *a, **k):
        if str(dst).endswith("metrics.json"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_replace(src, dst, *a, **k)

    monkeypatch.setattr(os, "replace", disk_full)
    with pytest.raises(OutputError, match=r"metrics\.json: cannot write \(No space left on device\)"):
        run_online(_cfg("filter.bundle_size=4", "overwrite=true"), out)
    monkeypatch.setattr(os, "replace", real_replace)
    assert _snapshot(out) == before  # the old result is whole; the new one was staged only
    staged = out / STAGING_DIR
    assert not [p for p in staged.iterdir() if ".tmp" in p.name]  # and no temporary file is left behind


def test_resume_refuses_another_configuration_listing_keys(tmp_path):
    class Stop(Exception):
        pass

    def stop(t, events):
        if t == 25:
            raise Stop

    out = tmp_path / "cut"
    with pytest.raises(Stop):
        run_online(_cfg("checkpoint_every=10"), out, on_step=stop)
    with pytest.raises(ConfigError, match=r"other settings for \['eval.threshold', 'posestream.seed', 'seed'\]: eval.threshold: saved 0.05, now 0.1"):
        run_online(_cfg("checkpoint_every=10", f"resume={out}", "seed=3", "eval.threshold=0.1"), out)
    m = run_online(_cfg("checkpoint_every=10", f"resume={out}"), out)
    assert m["n_frames"] == 40 and (out / "metrics.json").is_file()


# ----------------------------------------------------------------------------- item 10: provenance


def test_metrics_json_records_version_commit_seed_and_fingerprint(finished):
    from livepose import __version__
    from livepose.core.provenance import fingerprint

    m = json.loads((finished / "metrics.json").read_text())
    assert m["livepose_version"] == __version__ and m["seed"] == 0
    assert m["git_commit"] is None or len(m["git_commit"]) == 40
    inputs = m["fingerprint_inputs"]
    assert m["fingerprint"] == fingerprint(inputs) and m["fingerprint"].startswith("sha256:")
    assert inputs["dataset.n_frames"] == 40 and inputs["filter.bundle_size"] == 9 and inputs["method.voxel_size"] == 0.08
    for left_out in ("resume", "checkpoint_every", "save_meshes", "eval.workers", "overwrite"):
        assert left_out not in inputs


def test_the_fingerprint_covers_stream_and_weights_files_by_content(tmp_path):
    from livepose.core.provenance import fingerprint, run_inputs

    stream = tmp_path / "s.txt"
    stream.write_text("0 0 1 0 0 0 0 1 0 0 0 0 1 0\n")
    weights = tmp_path / "w.pt"
    weights.write_bytes(b"weights v1")
    cfg = {"posestream": {"name": "livepose", "file": "s.txt"}, "method": {"name": "m", "weights": str(weights), "threads": 4}}
    a = run_inputs(cfg, stream_file=stream, weights=weights)
    weights.write_bytes(b"weights v2")
    b = run_inputs(cfg, stream_file=stream, weights=weights)
    stream.write_text("0 0 1 0 0 5 0 1 0 0 0 0 1 0\n")
    c = run_inputs(cfg, stream_file=stream, weights=weights)
    assert len({fingerprint(a), fingerprint(b), fingerprint(c)}) == 3
    assert a["posestream.file"] == str(stream.resolve()) and "method.threads" not in a
    assert fingerprint(run_inputs({**cfg, "method": {**cfg["method"], "threads": 1}}, stream_file=stream, weights=weights)) == fingerprint(c)


# ----------------------------------------------------------------------------- item 2: nothing scores without data


def test_a_run_with_no_valid_depth_is_not_scored_and_exits_non_zero(tmp_path, capsys):
    with pytest.raises(DataFormatError, match=r"nothing was scored: all \d+ checkpoints are unscored: .*no valid depth "
                                              r"within eval.max_depth=1e-09 m"):
        run_online(_cfg("eval.max_depth=1e-9"), tmp_path / "a")
    m = json.loads((tmp_path / "a" / "metrics.json").read_text())  # written all the same: nothing computed is lost
    assert m["fscore"] is None and m["final_fscore"] is None and m["n_unscored_checkpoints"] == m["n_checkpoints"] > 0
    assert m["first_unscored_t"] is not None and "max_depth" in m["unscored_reason"]
    assert "unscored" in (tmp_path / "a" / "checkpoints.csv").read_text().splitlines()[0]
    # the CLI exits 1 with the reason; re-submitting the same run (a skip) fails the same way, never exit 0
    for _ in range(2):
        assert cli.main(["run", *TINY, "eval.max_depth=1e-9", f"hydra.run.dir={tmp_path / 'b'}"]) == 1
        assert "nothing was scored" in capsys.readouterr().err


def test_every_pose_lost_gives_no_checkpoint_and_an_error_saying_so(tmp_path):
    stream = tmp_path / "lost.txt"
    stream.write_text("".join(f"{t} {t}" + " nan" * 12 + "\n" for t in range(40)))
    with pytest.raises(DataFormatError, match=r"nothing was scored: no checkpoint in 40 frames: no bundle was integrated "
                                              r"\(0 keyframes"):
        run_online(_cfg("posestream=livepose", f"posestream.file={stream}"), tmp_path / "run")


def test_unscored_checkpoints_are_counted_and_left_out_of_the_means():
    from livepose.core.evaluation import OnlineEvaluator
    from livepose.core.datasets import open_dataset

    ds = open_dataset({"name": "synthetic", "n_frames": 12, "height": 40, "width": 48})
    ev = OnlineEvaluator({"stride": 4, "trim": False}, ds)
    lost = np.full((12, 4, 4), np.nan)
    row = ev.checkpoint(3, ds.gt_mesh(), lost[:4])  # no valid pose yet: the live GT is empty
    assert row["fscore"] is None and "no frame" in row["unscored"] and ev.n_unscored == 1
    good = ev.checkpoint(8, ds.gt_mesh(), ds.gt_poses[:9])
    assert good["fscore"] is not None and "unscored" not in good
    summary = ev.summary()
    assert summary["fscore"] == good["fscore"] and summary["n_unscored_checkpoints"] == 1 and summary["n_checkpoints"] == 2


# ----------------------------------------------------------------------------- item 7 / 9: run keys and device


@pytest.mark.parametrize("override, message", [
    ("seed=abc", r"seed: expected an integer, got 'abc'"),
    ("seed=1.5", r"seed: expected an integer, got 1.5"),
    ("checkpoint_every=abc", r"checkpoint_every: expected an integer >= 0, got 'abc'"),
    ("checkpoint_every=-1", r"checkpoint_every: expected an integer >= 0, got -1"),
    ("max_frames=0", r"max_frames: expected an integer >= 1 or null, got 0"),
    ("save_meshes=maybe", r"save_meshes: expected true or false or 'checkpoints', got 'maybe'"),
    ("align_gravity=sideways", r"align_gravity: expected true or false or 'auto', got 'sideways'"),
    ("overwrite=1", r"overwrite: expected true or false, got 1"),
    ("+max_frame=5", r"unknown key max_frame; valid keys: align_gravity, checkpoint_every, dataset, device"),
    ("device=gpu", r"device: expected cpu, cuda or cuda:N, got 'gpu'"),
    ("device=cuda", r"device=cuda: torch sees no CUDA GPU"),
    ("eval.workers=0", r"eval.workers: expected -1 \(all cores\) or an integer >= 1, got 0"),
    ("eval.threshold=nan", r"eval.threshold: expected a finite number, got nan"),
    ("+dataset.depth_scael=3", r"dataset=synthetic: unknown key depth_scael; valid keys: fps, height"),
    ("dataset.fps=0", r"dataset.fps: expected a finite number > 0, got 0"),
    ("dataset.loops=0", r"dataset.loops: expected a finite number >= 0.1 and <= 10, got 0"),
    ("+posestream.sed=3", r"posestream=simulated: unknown key sed; valid keys: fps, params, preset, seed"),
    ("posestream.fps=0", r"posestream.fps: expected a finite number > 0 or null, got 0"),
    ("method.voxel_size=inf", r"method.voxel_size: expected a finite number > 0, got inf"),
])
def test_bad_run_settings_are_clear_errors_naming_the_key(tmp_path, override, message):
    import torch

    if override == "device=cuda" and torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    with pytest.raises(ConfigError, match=message):
        run_online(_cfg(override), tmp_path / "run")
    assert not (tmp_path / "run").exists() or not any((tmp_path / "run").iterdir())  # refused before writing anything


def test_cuda_is_refused_for_a_method_that_computes_on_the_cpu_even_where_a_gpu_exists(monkeypatch, tmp_path):
    import torch

    from livepose.core.device import resolve_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert resolve_device("cuda:1") == torch.device("cuda:1") and resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ConfigError, match=r"device=cuda:2: this machine has 2 CUDA device"):
        resolve_device("cuda:2")
    with pytest.raises(ConfigError, match=r"device=cuda: method rgbd computes on cpu only \(MethodSpec.devices\)"):
        run_online(_cfg("device=cuda", "method=rgbd"), tmp_path / "run")


def test_run_settings_are_typed():
    s = run_settings(_cfg("seed=7", "max_frames=12", "align_gravity=true"))
    assert (s.seed, s.max_frames, s.align_gravity, s.checkpoint_every, s.overwrite) == (7, 12, True, 0, False)


# ----------------------------------------------------------------------------- issue 20: the callback API


class Recorder(RunCallback):
    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def on_run_start(self, ctx):
        self.calls.append(("start", ctx.start_t, ctx.n_frames, ctx.method, ctx.strategy, ctx.fingerprint))

    def on_step(self, ctx, t, events):
        for change in ctx.changes:
            e = change.event
            if e.kind == "update":
                assert change.stale_poses.shape == change.new_poses.shape == (len(change.views), 4, 4)
                assert not np.array_equal(change.stale_poses, change.new_poses, equal_nan=True)
            if e.kind == "new":
                assert change.stale_poses is None and change.new_poses.shape[0] == len(change.views)
        self.calls.append(("step", t, [e.kind for e in events], len(ctx.session.keyframes)))

    def on_checkpoint(self, ctx, t, row):
        assert len(ctx.evaluator.gt_mesh().vertices) > 0 and ctx.rows[-1] is row
        self.calls.append(("checkpoint", t, row["fscore"]))

    def on_run_end(self, ctx, metrics):
        self.calls.append(("end", metrics["n_checkpoints"]))


def test_callbacks_see_every_step_checkpoint_and_the_poses_of_each_update(tmp_path):
    rec = Recorder()
    old_style: list[int] = []
    # a 1 cm threshold: the simulator's local refinement then updates bundles within 40 frames
    # (its model 2 has no pass at the last frame that moved every bundle, docs/data.md)
    m = run_online(_cfg("filter.update_threshold_m=0.01"), tmp_path / "run", on_step=lambda t, events: old_style.append(t), callbacks=[rec])
    kinds = [c[0] for c in rec.calls]
    assert kinds[0] == "start" and kinds[-1] == "end" and kinds.count("step") == 40 == len(old_style)
    assert rec.calls[0][1:5] == (0, 40, "rgbd", "deintegrate") and rec.calls[0][5] == m["fingerprint"]
    checkpoints = [c for c in rec.calls if c[0] == "checkpoint"]
    assert len(checkpoints) == m["n_checkpoints"] and rec.calls[-1] == ("end", m["n_checkpoints"])
    assert any("update" in c[2] for c in rec.calls if c[0] == "step")  # the update branch of on_step ran


def test_a_refused_attempt_leaves_the_folders_hydra_config_describing_its_result(tmp_path, capsys):
    """Hydra rewrites .hydra/ before every attempt; livepose puts the finished run's copy back."""
    from omegaconf import OmegaConf

    out = tmp_path / "run"
    assert cli.main(["run", *TINY, f"hydra.run.dir={out}"]) == 0
    assert cli.main(["run", *TINY, "filter.update_threshold_m=0.3", f"hydra.run.dir={out}"]) == 1
    assert "other settings for ['filter.update_threshold_m']" in capsys.readouterr().err
    assert OmegaConf.load(out / ".hydra" / "config.yaml").filter.update_threshold_m == 0.45
    assert cli.main(["run", *TINY, "filter.update_threshold_m=0.3", "overwrite=true", f"hydra.run.dir={out}"]) == 0
    assert OmegaConf.load(out / ".hydra" / "config.yaml").filter.update_threshold_m == 0.3
    assert json.loads((out / "metrics.json").read_text())["fingerprint_inputs"]["filter.update_threshold_m"] == 0.3


def test_where_the_networks_compute_is_not_part_of_the_fingerprint():
    from livepose.core.provenance import result_inputs

    a = result_inputs({"device": "cpu", "method": {"name": "m", "device": "cpu", "voxel_size": 0.04}})
    b = result_inputs({"device": "cuda", "method": {"name": "m", "device": "cuda:1", "voxel_size": 0.04}})
    assert a == b == {"method.name": "m", "method.voxel_size": 0.04}


def test_a_finished_run_whose_flag_was_a_number_is_not_the_same_run(finished, tmp_path):
    """true and 1 (false and 0) are other settings for a plain-yaml method: refused naming the key, not skipped."""
    out = _copy(finished, tmp_path / "run")
    metrics = json.loads((out / "metrics.json").read_text())
    inputs = metrics["fingerprint_inputs"]
    key = next(k for k, v in sorted(inputs.items()) if isinstance(v, bool))
    inputs[key] = int(inputs[key])
    metrics["fingerprint"] = "sha256:" + "0" * 64
    (out / "metrics.json").write_text(json.dumps(metrics))
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        run_online(_cfg(), out)


def test_a_finished_run_that_recorded_its_device_is_the_same_run(finished, tmp_path):
    """Folders written before device left the fingerprint (dad9dc9) hold device and method.device: still skipped."""
    out = _copy(finished, tmp_path / "run")
    metrics = json.loads((out / "metrics.json").read_text())
    metrics["fingerprint_inputs"]["device"] = "cpu"
    metrics["fingerprint_inputs"]["method.device"] = "cpu"
    metrics["fingerprint"] = "sha256:" + "0" * 64  # hashed with those keys
    (out / "metrics.json").write_text(json.dumps(metrics))
    assert run_online(_cfg(), out)["skipped"] is True


def test_the_results_table_does_not_split_runs_by_a_recorded_device():
    """Runs recorded before device left the fingerprint are one row with the newer ones, not 'device=cpu' rows."""
    from livepose.core.evaluation.table import variant_labels

    old = {"fingerprint_inputs": {"device": "cpu", "method.name": "m", "method.device": "cpu", "method.voxel_size": 0.04}}
    new = {"fingerprint_inputs": {"method.name": "m", "method.voxel_size": 0.04}}
    assert variant_labels([old, new]) == ["", ""]
