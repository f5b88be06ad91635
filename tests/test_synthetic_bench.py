"""`livepose bench render` runs and reports a table plus one JSON line (timings not asserted)."""

from __future__ import annotations

import json

from livepose.core.cli import main


def test_bench_render_reports_json(capsys):
    assert main(["bench", "render", "frames=3", "warmup=1", "sizes=[[24,32],[48,64]]", "dataset.n_frames=20"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    res = json.loads(out[-1])
    assert res["bench"] == "render" and [(r["height"], r["width"]) for r in res["results"]] == [(24, 32), (48, 64)]
    assert all(r["mean_ms"] > 0 and r["raycast_ms"] > 0 for r in res["results"])
    assert any("64x48" in line for line in out)


def test_bench_render_needs_synthetic(capsys, tmp_path):
    assert main(["bench", "render", "dataset=dvmvs", f"dataset.root={tmp_path}"]) == 1
