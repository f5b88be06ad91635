"""Sweeps at scale: experiment files, scene labels, launchers (joblib, submitit), resumable sweeps, threads."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from livepose.core import cli
from livepose.core.config import compose, scene_label

#: tiny end-to-end settings (as tests/test_run.py): 80 synthetic frames, one loop closure
TINY = ["dataset.n_frames=80", "dataset.height=120", "dataset.width=160", "method.voxel_size=0.08",
        "eval.stride=8", "eval.trim=false"]
STRATEGIES = ("no_updates", "reintegrate", "deintegrate", "from_scratch")

pytestmark = pytest.mark.usefixtures("keep_logging")


def _sweep_config(overrides):
    """The hydra node of a composed multirun config (sweeper params, sweep dir and subdir)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="livepose.configs", version_base="1.3"):
        return hydra_compose(config_name="run", overrides=list(overrides), return_hydra_config=True)


def test_scene_labels_name_the_scene_folder_safely():
    assert scene_label({"name": "synthetic", "scene": 0, "seed": 0}) == "room0"
    assert scene_label({"name": "synthetic", "scene": 2, "seed": 5}) == "room2_seed5"
    assert scene_label({"name": "dvmvs", "root": "../shared/data/hololens-000/", "scene": None}) == "hololens-000"
    assert scene_label({"name": "scannet", "root": "/d/scans/scene0707_00", "scene": "my scene/1"}) == "my-scene-1"
    assert scene_label({"name": "tum"}) == "scene"


@pytest.mark.parametrize("name", ["table1", "table2", "ablation_threshold", "ablation_bundle_size", "ablation_recompute_depth"])
def test_every_experiment_is_a_multirun_with_a_stable_folder(name):
    cfg = _sweep_config([f"experiment={name}", "dataset=hololens"])
    hydra = cfg.hydra
    assert hydra.mode.name == "MULTIRUN" and hydra.sweeper.params
    assert "${now:" not in str(hydra.sweep.dir) and str(hydra.sweep.dir).startswith(f"outputs/experiments/{name}/")


def test_table1_sweeps_the_four_strategies_and_table2_rows_set_method_and_strategy():
    cfg = _sweep_config(["experiment=table1", "method=deepvideomvs"])
    assert [s.strip() for s in cfg.hydra.sweeper.params.strategy.split(",")] == list(STRATEGIES)
    assert cfg.hydra.sweep.dir == "outputs/experiments/table1/deepvideomvs_synthetic"
    want = {"a": ("neuralrecon", "deintegrate", {}), "b": ("neuralrecon", "from_scratch", {}),
            "c": ("neuralrecon", "from_scratch", {"weights": "static"}), "d": ("deepvideomvs", "deintegrate", {}),
            "e": ("deepvideomvs", "deintegrate", {"network": "pair"}),
            "f": ("deepvideomvs", "deintegrate", {"recompute_depth_on_update": True})}
    assert _sweep_config(["experiment=table2"]).hydra.sweeper.params["+table2_row"] == ",".join(want)
    for row, (method, strategy, keys) in want.items():
        cfg = compose("run", [f"+table2_row={row}"])
        assert (cfg.method.name, cfg.strategy.name) == (method, strategy)
        for k, v in keys.items():
            assert cfg.method[k] == v


def test_cluster_profiles_set_a_thread_count_per_job():
    local = _sweep_config(["cluster=local"])
    assert local.threads == 1 and "joblib" in local.hydra.launcher._target_.lower()
    slurm = _sweep_config(["cluster=slurm", "experiment=table1", "threads=8"])
    assert slurm.hydra.launcher.cpus_per_task == 8 and "slurm" in slurm.hydra.launcher._target_.lower()
    assert slurm.hydra.launcher.name == "livepose_rgbd_synthetic"


def test_threads_key_sets_torch_and_the_tsdf_engine():
    import torch

    from livepose.core.runner import run_settings
    from livepose.core.threads import apply_threads
    from livepose.core.tsdf import set_num_threads

    assert run_settings(compose("run", ["threads=2"])).threads == 2
    from livepose.core.errors import ConfigError

    with pytest.raises(ConfigError, match="threads"):
        run_settings(compose("run", ["threads=0"]))
    before_torch, before_tsdf = torch.get_num_threads(), set_num_threads(None)
    try:
        apply_threads(1)
        assert torch.get_num_threads() == 1 and set_num_threads(None) == 1
    finally:
        torch.set_num_threads(before_torch)
        set_num_threads(before_tsdf)


def _runs(sweep: Path) -> dict[str, dict]:
    return {d.name: json.loads((d / "metrics.json").read_text()) for d in sweep.iterdir() if (d / "metrics.json").is_file()}


@pytest.mark.slow
def test_table1_through_joblib_then_resubmitted_skips_every_job(tmp_path, capsys):
    """experiment=table1 on two joblib workers runs the four strategies; the same command again
    finds them in its stable folder and skips all four (logged in each job's log, nothing rewritten);
    `livepose report` gives one row per strategy, captioned with the evaluation's stride."""
    sweep = tmp_path / "table1"
    argv = ["run", "experiment=table1", "cluster=local", "hydra.launcher.n_jobs=2", f"hydra.sweep.dir={sweep}", *TINY]
    assert cli.main(argv) == 0
    runs = _runs(sweep)
    assert sorted(runs) == sorted(f"rgbd_{s}_room0" for s in STRATEGIES)
    assert all(m["fscore"] is not None and m["eval_stride"] == 8 for m in runs.values())
    stamps = {name: (sweep / name / "metrics.json").stat().st_mtime_ns for name in runs}
    capsys.readouterr()
    assert cli.main(argv) == 0
    assert {name: (sweep / name / "metrics.json").stat().st_mtime_ns for name in runs} == stamps
    for name in runs:
        assert "skipped: the folder already holds the finished result" in (sweep / name / "livepose.log").read_text()
    assert cli.main(["report", str(sweep)]) == 0
    out = capsys.readouterr().out
    with (sweep / "table.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert sorted(r["strategy"] for r in rows) == sorted(STRATEGIES) and all(r["n_scenes"] == "1" for r in rows)
    assert "eval.stride=8" in out and "approximation" in out


@pytest.mark.slow
def test_submitit_local_runs_a_sweep_and_a_failed_job_does_not_stop_the_others(tmp_path):
    sweep = tmp_path / "sub"
    argv = ["run", "-m", "hydra/launcher=submitit_local", f"hydra.sweep.dir={sweep}", "hydra.sweep.subdir=${eval.max_depth}",
            "strategy=deintegrate", "eval.max_depth=3.0,-1.0", *TINY]
    assert cli.main(argv) == 1  # the failed job ran in a process of its own; the sweep's exit status still says so
    assert sorted(_runs(sweep)) == ["3.0"]
    error = (sweep / "-1.0" / "livepose-error.log").read_text()
    assert "eval.max_depth" in error and "positive" in error


def test_a_sweep_with_a_failed_job_exits_1_naming_it_and_an_old_failure_is_not_counted_again(tmp_path, capfd):
    """No lost runs: a failed job does not stop the others, but the sweep's exit status is 1 and
    the log names the folder; a later sweep into the same folder that does not fail exits 0."""
    from livepose.core.commands.run import SweepFailures

    sweep = tmp_path / "sw"
    base = ["run", "-m", f"hydra.sweep.dir={sweep}", "hydra.sweep.subdir=${eval.max_depth}", "strategy=deintegrate", *TINY]
    assert cli.main([*base, "eval.max_depth=3.0,-1.0"]) == 1
    assert sorted(_runs(sweep)) == ["3.0"] and (sweep / "-1.0" / "livepose-error.log").is_file()
    assert SweepFailures.failed == [str(sweep / "-1.0")]
    assert "1 job(s) of this sweep failed" in capfd.readouterr().err
    assert cli.main([*base, "eval.max_depth=3.0"]) == 0  # skipped as finished; the old error log is older than this sweep
    assert SweepFailures.failed == []


def test_a_job_crashing_with_a_bug_still_lets_the_sweep_name_every_failed_job(tmp_path, capfd, monkeypatch):
    """A bug (not a livepose error) in one job: Hydra's basic launcher runs the others, then
    raises before the sweep's end hook; the failed folders, the crashed one and one refused
    with a config error, are still named, and the crash itself is shown, not swallowed."""
    import livepose.core.runner as runner
    from livepose.core.commands.run import SweepFailures

    real = runner.run_online

    def crash_at_two_metres(cfg, out_dir):
        if float(cfg.eval.max_depth) == 2.0:
            raise RuntimeError("a plugin's bug")
        return real(cfg, out_dir)

    monkeypatch.setattr(runner, "run_online", crash_at_two_metres)
    sweep = tmp_path / "sw"
    argv = ["run", "-m", f"hydra.sweep.dir={sweep}", "hydra.sweep.subdir=${eval.max_depth}", "strategy=deintegrate",
            *TINY, "eval.max_depth=2.0,-1.0,3.0"]
    with pytest.raises(RuntimeError, match="a plugin's bug"):
        cli.main(argv)
    err = capfd.readouterr().err
    assert "2 job(s) of this sweep failed" in err
    assert str(sweep / "2.0") in err and str(sweep / "-1.0") in err
    assert sorted(_runs(sweep)) == ["3.0"]  # the job after the crash ran
    assert "a plugin's bug" in (sweep / "2.0" / "livepose-error.log").read_text()
    assert SweepFailures._open is None


def test_split_files_give_one_sweep_value_and_bad_ones_name_the_line(tmp_path, capsys):
    from livepose.core.commands.split import read_split, split_path
    from livepose.core.errors import ConfigError, DataFormatError

    test_split = read_split(split_path("scannet_test"))
    assert len(test_split) == 100 and test_split[0] == "scene0707_00" and test_split[-1] == "scene0806_00"
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    good = tmp_path / "two.txt"
    good.write_text("# two scenes\na\n\nb  # the second\n")
    assert cli.main(["split", str(good), "--root", str(tmp_path)]) == 0
    assert capsys.readouterr().out.strip() == "a,b"
    for text, where in (("a\nb,c\n", ":2:"), ("a\n../x\n", ":2:"), ("a\nb\na\n", "listed twice"), ("# none\n", "no scene")):
        bad = tmp_path / "bad.txt"
        bad.write_text(text)
        with pytest.raises(DataFormatError, match=where):
            read_split(bad)
    good.write_text("a\nc\n")
    with pytest.raises(ConfigError, match="1 of 2 scenes are not folders.*c"):
        read_split(good, tmp_path)
    with pytest.raises(ConfigError, match="shipped: hololens_sample, scannet_test"):
        split_path("nosuch")
    # a scene of the split selects its folder through dataset.root's interpolation
    cfg = compose("run", ["dataset=dvmvs", "dataset.root=/data/scans/${dataset.scene}", "dataset.scene=scene0707_00"])
    assert cfg.dataset.root == "/data/scans/scene0707_00" and scene_label(cfg.dataset) == "scene0707_00"


def test_slurm_partition_and_account_come_from_the_environment(monkeypatch):
    monkeypatch.setenv("LIVEPOSE_SLURM_PARTITION", "cpu-long")
    monkeypatch.setenv("LIVEPOSE_SLURM_ACCOUNT", "lab")
    launcher = _sweep_config(["cluster=slurm"]).hydra.launcher
    assert (launcher.partition, launcher.account) == ("cpu-long", "lab")
    monkeypatch.delenv("LIVEPOSE_SLURM_PARTITION")
    assert _sweep_config(["cluster=slurm"]).hydra.launcher.partition is None


def test_a_missing_launcher_says_which_extra_brings_it(capsys):
    assert cli.main(["run", "-m", "hydra/launcher=nosuchlauncher"]) == 1
    assert "pip install 'livepose[cluster]'" in capsys.readouterr().err


def test_a_refused_attempt_then_a_skip_of_the_finished_run_is_not_reported_as_failed(tmp_path):
    """A folder's last attempt decides: a finished run, a refused attempt with other settings
    (error log newer than metrics.json), then the original settings again (skipped as finished,
    nothing rewritten): `livepose report` must not name the folder as failed, and a sweep that
    only skipped it exits 0."""
    from livepose.core.evaluation.rundir import folders_without_result

    run = tmp_path / "r"
    base = ["run", f"hydra.run.dir={run}", "strategy=deintegrate", *TINY]
    assert cli.main(base) == 0
    stamp = (run / "metrics.json").stat().st_mtime_ns
    assert cli.main([*base, "method.voxel_size=0.1"]) == 1  # refused: the folder holds another config's result
    assert "holds the finished result of other settings" in (run / "livepose-error.log").read_text()
    ((_, why),) = folders_without_result([run])
    assert why.startswith("its last attempt failed")
    assert cli.main(base) == 0  # skipped
    assert (run / "metrics.json").stat().st_mtime_ns == stamp
    assert folders_without_result([run]) == []
    sweep = ["run", "-m", f"hydra.sweep.dir={tmp_path}", "hydra.sweep.subdir=r", "strategy=deintegrate", *TINY]
    assert cli.main(sweep) == 0


def test_sweep_failures_counts_a_failure_of_this_sweep_even_when_a_later_line_resolved_it(tmp_path):
    """Two jobs of one sweep in one folder (a subdir that does not name what the sweep varies): one
    fails, the other then skips the finished run and closes the log with a 'resolved:' line; the
    failure of this sweep is still counted. Lines from earlier submissions are not."""
    from omegaconf import OmegaConf

    from livepose.core.commands.run import SweepFailures

    job = tmp_path / "sweep" / "0"
    job.mkdir(parents=True)
    log = job / "livepose-error.log"
    log.write_text("2026-12-23 10:00:00 ConfigError: old\n2026-12-23 10:01:00 resolved: this attempt ended well\n")
    cfg = OmegaConf.create({"hydra": {"sweep": {"dir": str(tmp_path / "sweep")}}})
    cb = SweepFailures()
    cb.on_multirun_start(cfg)
    with log.open("a") as fh:
        fh.write("2026-12-23 11:00:00 ConfigError: holds the finished result of other settings\n"
                 "2026-12-23 11:00:05 resolved: this attempt ended with the result in metrics.json\n")
    cb.on_multirun_end(cfg)
    assert SweepFailures.failed == [str(job)]
    cb.on_multirun_start(cfg)
    with log.open("a") as fh:
        fh.write("2026-12-23 12:00:00 resolved: this attempt ended with the result in metrics.json\n")
    cb.on_multirun_end(cfg)
    assert SweepFailures.failed == []


def test_a_job_whose_folder_cannot_hold_its_error_log_is_still_named_by_the_sweep(tmp_path, capfd):
    """No lost runs: when the job's own folder cannot be written (here its error log's name is taken
    by a folder), the failure goes to the sweep folder's log, and the sweep still exits 1 naming the job."""
    from livepose.core.commands.run import SWEEP_FAILURE_FILE, SweepFailures

    sweep = tmp_path / "sw"
    (sweep / "-1.0" / "livepose-error.log").mkdir(parents=True)  # open(..., "a") on it raises IsADirectoryError
    argv = ["run", "-m", f"hydra.sweep.dir={sweep}", "hydra.sweep.subdir=${eval.max_depth}", "strategy=deintegrate",
            "eval.max_depth=3.0,-1.0", *TINY]
    assert cli.main(argv) == 1
    assert SweepFailures.failed == [str(sweep / "-1.0")]
    record = (sweep / SWEEP_FAILURE_FILE).read_text()
    assert record.startswith(f"{sweep / '-1.0'}\t") and "eval.max_depth" in record
    assert SWEEP_FAILURE_FILE in capfd.readouterr().err
