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
