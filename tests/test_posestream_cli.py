"""`livepose posestream simulate|stats` end to end (small synthetic settings)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from livepose.core.cli import main
from livepose.core.posestream import read_posestream


def test_simulate_then_stats(tmp_path, capsys):
    out = tmp_path / "s.txt"
    rc = main(["posestream", "simulate", "dataset.n_frames=120", "dataset.width=64", "dataset.height=48",
               "posestream.preset=mild", f"posestream.out={out}"])
    assert rc == 0
    s = read_posestream(out)
    assert s.n_frames == 120
    capsys.readouterr()
    png = tmp_path / "h.png"
    assert main(["posestream", "stats", str(out), "--plot", str(png)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    st = json.loads(lines[-1])
    for key in ("n_frames", "n_estimates", "n_update_events", "frac_updated", "frac_ge_0_5m", "frac_ge_1m", "frac_ge_2m"):
        assert key in st
    assert st["n_frames"] == 120 and st["n_estimates"] == len(s)
    assert png.stat().st_size > 1000 and png.read_bytes()[:4] == b"\x89PNG"
    # the same stream again: deterministic
    out2 = tmp_path / "s2.txt"
    main(["posestream", "simulate", "dataset.n_frames=120", "dataset.width=64", "dataset.height=48",
          "posestream.preset=mild", f"posestream.out={out2}"])
    assert out2.read_bytes() == out.read_bytes()


def test_static_stream_file(tmp_path, capsys):
    out = tmp_path / "static.txt"
    assert main(["posestream", "simulate", "posestream=static", "dataset.n_frames=50", f"posestream.out={out}"]) == 0
    st = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert st["n_estimates"] == 50 and st["frac_updated"] == 0.0 and st["n_update_events"] == 0


def test_errors(tmp_path, capsys):
    assert main(["posestream", "simulate", "dataset.n_frames=50"]) == 1
    assert "posestream.out=FILE is required" in capsys.readouterr().err
    bad = tmp_path / "bad.txt"
    bad.write_text("0 0 1 0 0\n")
    assert main(["posestream", "stats", str(bad)]) == 1
    assert "bad.txt:1: expected 14 numbers" in capsys.readouterr().err
    assert main(["posestream", "frobnicate"]) == 2


def test_stats_with_a_dataset_reports_ground_truth_figures(tmp_path, capsys):
    """The static stream of a dataset, measured against that dataset: no tracking error, the
    same keyframes on the stream as on the ground truth, no bundle update."""
    small = ["dataset.n_frames=90", "dataset.width=64", "dataset.height=48"]
    out = tmp_path / "static.txt"
    assert main(["posestream", "simulate", "posestream=static", *small, f"posestream.out={out}"]) == 0
    capsys.readouterr()
    assert main(["posestream", "stats", str(out), "dataset=synthetic", *small]) == 0
    text = capsys.readouterr().out
    st = json.loads(text.strip().splitlines()[-1])
    assert st["rpe_reference"] == "ground_truth" and st["rpe_pairs"] == 89
    assert st["rpe_trans_median_mm"] < 1e-9 and st["rpe_rot_p95_deg"] < 1e-6
    assert st["n_keyframes"] == st["n_keyframes_gt"] > 10
    assert st["n_bundle_updates"] == 0 and st["n_bundles"] == st["n_keyframes"] // 9
    assert st["updates_per_frame"]["max"] == 0 and [g["upto_frame"] for g in st["growth"]] == [22, 45, 67, 90]
    assert "on the ground truth (posestream=static)" in text
    # the filter settings reach the keyframes: 2 cm keyframes give more of them
    assert main(["posestream", "stats", str(out), "filter.keyframe_translation_m=0.02"]) == 0
    st2 = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert st2["n_keyframes"] > st["n_keyframes"] and st2["n_keyframes_gt"] is None and st2["rpe_reference"] == "final_estimates"


def test_stats_of_a_simulated_stream_and_its_plot(tmp_path, capsys):
    small = ["dataset.n_frames=150", "dataset.width=64", "dataset.height=48"]
    out = tmp_path / "s.txt"
    png = tmp_path / "h.png"
    assert main(["posestream", "simulate", *small, f"posestream.out={out}", "--plot", str(png)]) == 0
    st = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    # simulate measures against the dataset it simulated on
    assert st["rpe_reference"] == "ground_truth" and st["n_keyframes_gt"] is not None
    assert 0 < st["rpe_trans_median_mm"] < 8.0 and st["n_bundle_updates"] >= 1
    assert st["updates_per_frame"]["median"] >= 1
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_stats_bad_overrides_and_a_dataset_too_short(tmp_path, capsys):
    small = ["dataset.n_frames=60", "dataset.width=64", "dataset.height=48"]
    out = tmp_path / "s.txt"
    assert main(["posestream", "simulate", "posestream=static", *small, f"posestream.out={out}"]) == 0
    capsys.readouterr()
    assert main(["posestream", "stats", str(out), "method=rgbd"]) == 1
    assert "expected dataset=... / dataset.KEY=... / filter.KEY=... overrides" in capsys.readouterr().err
    assert main(["posestream", "stats", str(out), "filter.bundle_size=0"]) == 1
    assert "filter.bundle_size: expected an integer >= 1" in capsys.readouterr().err
    assert main(["posestream", "stats", str(out), "dataset=synthetic", "dataset.n_frames=40"]) == 1
    err = capsys.readouterr().err
    assert "s.txt: an estimate for frame 40" in err and "the dataset has only 40 frames" in err
