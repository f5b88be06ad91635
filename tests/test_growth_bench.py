"""``livepose bench growth`` end to end on tiny rooms."""

from __future__ import annotations

import json

from livepose.core.cli import main


def test_growth_bench_rows(tmp_path, capsys):
    rc = main(["bench", "growth", "frames=60,200", "strategies=deintegrate,no_updates", "dataset.width=64", "dataset.height=48",
               "method.voxel_size=0.08", "filter.update_threshold_m=0.1", "--out", str(tmp_path)])
    assert rc == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rows = out["rows"]
    assert [r["frames"] for r in rows] == [60, 200] and [r["loops"] for r in rows] == [0.18, 0.6]
    for r in rows:
        # the filter decides the same for every strategy; the runs wrote their metrics
        for s in ("deintegrate", "no_updates"):
            m = json.loads((tmp_path / f"{r['frames']}_{s}" / "metrics.json").read_text())
            assert (m["n_keyframes"], m["n_bundles_new"]) == (r["keyframes"], r["bundles"]) and m["recon_s"] == r[f"{s}_recon_s"]
            applied = m["n_bundles_update"] if s == "deintegrate" else m["n_skipped"]
            assert applied == r["updates"]
        assert r["bundles"] >= 1 and r["deintegrate_recon_s"] > 0
    assert rows[1]["keyframes"] > rows[0]["keyframes"] and rows[1]["updates"] > 0


def test_growth_bench_bad_options(capsys):
    assert main(["bench", "growth", "frames=1000,abc"]) == 1
    assert "frames must be a comma list of integers" in capsys.readouterr().err
    assert main(["bench", "growth", "frames"]) == 1
    assert "expected frames=..., strategies=... or run overrides" in capsys.readouterr().err
