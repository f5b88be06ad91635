"""`livepose bench eval`: its output contract on a short stretch of the hololens sample (not its speed)."""

from __future__ import annotations

import json

import pytest

from livepose.core.commands import bench


@pytest.mark.shared
@pytest.mark.slow
def test_bench_eval_prints_a_table_then_one_json_line(hololens_dir, tmp_path, capsys):
    rc = bench.main(["eval", f"dataset.root={hololens_dir}", "max_frames=30", "--out", str(tmp_path), "--repeat", "2"])
    assert rc == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert any(line.startswith("| evaluation (eval_s") for line in lines)
    result = json.loads(lines[-1])
    assert result["n_frames"] == 30 and result["n_checkpoints"] >= 1
    for key in ("recon_method_s", "recon_run_wall_s", "eval_s", "eval_run_wall_s", "recon_run_cpu_s", "eval_run_cpu_s"):
        assert result[key] > 0, key
    assert set(result["parts_s"]) == {"gt_fuse_s", "gt_mesh_s", "trim_cull_s", "trim_render_s", "trim_fuse_s", "trim_mesh_s", "metrics_s"}
    assert sum(result["parts_s"].values()) <= result["eval_s"] * 1.01
    assert result["repeat"] == 2 and len(result["pairs"]) == 2  # medians of two alternating pairs
    assert len({p["fscore"] for p in result["pairs"]}) == 1 and result["fscore"] == result["pairs"][0]["fscore"]
    ratios = sorted(p["eval_over_recon_run_cpu"] for p in result["pairs"])
    assert ratios[0] <= result["eval_over_recon_run_cpu"] <= ratios[1]
    assert (tmp_path / "with_eval" / "metrics.json").is_file() and (tmp_path / "recon_only" / "metrics.json").is_file()
    off = json.loads((tmp_path / "recon_only" / "metrics.json").read_text())
    assert off["fscore"] is None and off["eval_s"] == 0.0


def test_bench_eval_refuses_repeats_that_score_differently_in_any_metric(tmp_path, monkeypatch):
    """The bench reports the last run's F-score and chamfer as the config's: repeats that agree
    on the F-score but not on the chamfer (or another metric) must stop it too, not print one
    of them (fast: the runs are stubbed, only the bookkeeping of main is under test)."""
    from livepose.core.bench import eval as bench_eval

    calls = {"n": 0}

    def fake_run(overrides, out_dir):
        calls["n"] += 1
        if "eval.enabled=false" in overrides:
            return {"recon_s": 1.0, "fscore": None}, 2.0, 2.0
        chamfer = 0.05 if calls["n"] < 5 else 0.06  # the second with-eval run's chamfer differs
        return {"recon_s": 1.0, "eval_s": 1.0, "fscore": 0.9, "chamfer": chamfer, "n_checkpoints": 3}, 3.0, 3.0

    monkeypatch.setattr(bench_eval, "_one_run", fake_run)
    with pytest.raises(RuntimeError, match="scored differently"):
        bench_eval.main(["--out", str(tmp_path), "--repeat", "2"])
