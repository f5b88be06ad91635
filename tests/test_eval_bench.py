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
