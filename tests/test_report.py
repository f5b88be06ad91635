"""`livepose report` and format_table on hand-written run directories."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from livepose.core.cli import main as cli
from livepose.core.evaluation import aggregate_rows, format_table

BASE = dict(method="rgbd", integration="Linear (TSDF)", dataset="dvmvs", n_frames=40, n_keyframes=30, n_checkpoints=3, wall_s=1.0, recon_s=0.5, eval_s=0.4)
STRATS = {
    # strategy: (acc, comp, chamfer, prec, recall, fscore, latency new, latency update)
    "no_updates": (0.09, 0.20, 0.145, 0.50, 0.40, 0.444, 100.0, 0.0),
    "reintegrate": (0.08, 0.18, 0.130, 0.55, 0.45, 0.495, 110.0, 90.0),
    "deintegrate": (0.06, 0.15, 0.105, 0.65, 0.55, 0.596, 105.0, 180.0),
    "from_scratch": (0.06, 0.16, 0.110, 0.64, 0.54, 0.586, 104.0, 900.0),
}
KEYS = ("acc", "comp", "chamfer", "prec", "recall", "fscore", "latency_new_ms", "latency_update_ms")


def _write_run(d: Path, strategy: str, scene: str = "hololens-000", scale: float = 1.0, update_ts=(20,)) -> Path:
    d.mkdir(parents=True)
    vals = dict(zip(KEYS, STRATS[strategy]))
    vals = {k: (v * scale if k in ("acc", "comp", "chamfer") else v) for k, v in vals.items()}
    (d / "metrics.json").write_text(json.dumps({**BASE, "strategy": strategy, "scene": scene, **vals}))
    kinds = {10: "new", 20: "new;update" if strategy != "no_updates" else "new;skipped", 30: "new"}
    with (d / "checkpoints.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t", "acc", "comp", "chamfer", "prec", "recall", "fscore", "n_pred_points", "n_gt_points", "eval_ms", "kinds"])
        for i, t in enumerate((10, 20, 30)):
            w.writerow([t, 0.1, 0.2, 0.15, 0.5, 0.5, vals["fscore"] - 0.05 * (2 - i), 100, 120, 12.5, kinds[t]])
    events = [{"t": 10, "kind": "new", "bundle_id": 0, "frames": [0, 1], "update_distance": 0.0, "latency_ms": 5.0}]
    for t in update_ts:
        kind = "skipped" if strategy == "no_updates" else "update"
        events.append({"t": t, "kind": kind, "bundle_id": 0, "frames": [0, 1], "update_distance": 0.5, "latency_ms": 7.0})
    (d / "events.jsonl").write_text("\n".join(json.dumps(e) for e in events) + "\n")
    return d


def test_format_table_has_the_paper_layout_and_marks_best_and_second_per_method():
    rows = [{**BASE, "strategy": s, **dict(zip(KEYS, v))} for s, v in STRATS.items()]
    rows.append({**BASE, "method": "other", "strategy": "deintegrate", **dict(zip(KEYS, STRATS["no_updates"]))})
    rows.append({**BASE, "strategy": "perfect_deintegrate", **dict(zip(KEYS, STRATS["deintegrate"]))})
    text = format_table(rows)
    lines = text.splitlines()
    assert lines[0].split("|")[1:-1] == [
        " Base method ", " Integration ", " Strategy ", " Acc↓ ", " Comp↓ ", " Chamfer↓ ", " Prec↑ ", " Recall↑ ", " F-score↑ ", " Latency new (ms) ", " Latency update (ms) "
    ]
    body = {line.split("|")[3].strip(): line for line in lines[2:7]}  # the rgbd rows
    de = body["De-integration"]
    assert "**0.596**" in de and "**0.105**" in de and "**0.060**" in de  # best fscore, chamfer, acc among online rows
    re_ = body["Re-integration"]
    assert "<u>0.495</u>" in re_ and "<u>0.130</u>" in re_ and "<u>0.080</u>" in re_  # second best underlined
    assert "**" not in body["No updates"] and "<u>" not in body["No updates"]
    # the references are set apart: labelled, after the online rows, never marked (from scratch ties acc here)
    assert "**" not in body["From scratch (reference)"] and "<u>" not in body["From scratch (reference)"]
    assert "**" not in body["Perfect de-integration (reference)"]
    assert "| 900 |" in body["From scratch (reference)"]  # latency: whole ms, not marked
    # a method with a single row has nothing to compare: no marks
    other = [line for line in lines if "other" in line]
    assert len(other) == 1 and "**" not in other[0] and "<u>" not in other[0]
    # online rows in the paper's strategy order, then the references; the method name only on its first row
    strategies = [line.split("|")[3].strip() for line in lines[2:7]]
    assert strategies == ["No updates", "Re-integration", "De-integration", "From scratch (reference)",
                          "Perfect de-integration (reference)"]
    assert [line.split("|")[1].strip() for line in lines[2:7]] == ["rgbd", "", "", "", ""]


def test_ties_as_printed_share_a_mark_and_the_second_is_the_next_value():
    rows = [{"method": "m", "strategy": s, "fscore": f} for s, f in
            (("no_updates", 0.5001), ("reintegrate", 0.4998), ("deintegrate", 0.4))]
    body = format_table(rows).splitlines()[2:]
    assert "**0.500**" in body[0] and "**0.500**" in body[1]  # equal as printed: both best
    assert "<u>0.400</u>" in body[2]


def test_table2_layout_letters_rows_and_ranks_every_row_per_method():
    nr = {"integration": "Non-linear (features)", "latency_new_ms": 211.0}
    rows = [
        {**nr, "method": "neuralrecon", "strategy": "deintegrate", "fscore": 0.577, "latency_update_ms": 426.0},
        {**nr, "method": "neuralrecon", "strategy": "from_scratch", "fscore": 0.581, "latency_update_ms": 5487.0},
        {**nr, "method": "neuralrecon", "strategy": "from_scratch", "variant": "weights=static.pt", "fscore": 0.544,
         "latency_update_ms": 4724.0},
        {"method": "deepvideomvs", "strategy": "deintegrate", "fscore": 0.554, "latency_new_ms": 1031.0, "latency_update_ms": 287.0},
        {"method": "deepvideomvs", "strategy": "deintegrate", "variant": "recompute_depth_on_update=true", "fscore": 0.545,
         "latency_new_ms": 1031.0, "latency_update_ms": 1233.0},
    ]
    lines = format_table(rows, table=2).splitlines()
    assert lines[0].split("|")[1:-1] == ["  ", " Method ", " F-score↑ ", " Latency new (ms) ", " Latency update (ms) "]
    assert "**neuralrecon** (Non-linear (features))" in lines[2]
    assert lines[3].startswith("| (a) | De-integration | <u>0.577</u> | 211 | 426 |")
    assert lines[4].startswith("| (b) | From scratch | **0.581** |")  # the upper bound competes in Table 2
    assert lines[5].startswith("| (c) | From scratch [weights=static.pt] | 0.544 |")
    assert "**deepvideomvs**" in lines[6]
    assert lines[7].startswith("| (d) | De-integration | **0.554** | 1,031 | 287 |")
    assert lines[8].startswith("| (e) | De-integration [recompute_depth_on_update=true] | <u>0.545</u> |")
    with pytest.raises(ValueError, match="expected 1 or 2"):
        format_table(rows, table=3)


def test_table2_rows_run_as_paper_rows_keep_the_papers_letters_and_order(tmp_path, capsys):
    """experiment=table2 records each run's row (metrics.json table2_row): the report prints (d), (e), (f)
    in that order whatever the variant labels sort to, also when only the DeepVideoMVS rows were run."""
    dv = {"method": "deepvideomvs", "integration": "Linear (TSDF)", "strategy": "deintegrate", "dataset": "dvmvs",
          "scene": "hololens-000", "latency_new_ms": 1000.0, "latency_update_ms": 60.0}
    runs = {"d": ({"method.network": "fusion", "method.recompute_depth_on_update": False}, 0.153),
            "e": ({"method.network": "pair", "method.recompute_depth_on_update": False}, 0.149),
            "f": ({"method.network": "fusion", "method.recompute_depth_on_update": True}, 0.157)}
    for letter, (inputs, fscore) in runs.items():
        d = tmp_path / "t2" / letter
        d.mkdir(parents=True)
        (d / "metrics.json").write_text(json.dumps({**dv, "fscore": fscore, "table2_row": letter,
                                                    "fingerprint_inputs": {"method.name": "deepvideomvs", **inputs}}))
    assert cli(["report", "--table", "2", str(tmp_path / "t2")]) == 0
    lines = (tmp_path / "t2" / "table.md").read_text().splitlines()
    assert [ln.split("|")[1].strip() for ln in lines[3:6]] == ["(d)", "(e)", "(f)"]
    assert "network=pair" in lines[4] and "recompute_depth_on_update=true" in lines[5]
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "metrics.json").write_text(json.dumps({**dv, "table2_row": "<b>x</b>"}))
    assert cli(["report", str(bad)]) == 1
    assert "'table2_row' must be a short row name" in capsys.readouterr().err


def test_missing_values_print_as_a_dash():
    text = format_table([{"method": "m", "strategy": "deintegrate", "acc": None, "fscore": float("nan")}])
    row = text.splitlines()[2]
    assert row.count("–") == 8 and "nan" not in row.lower()  # None, NaN and absent values alike


def test_aggregate_averages_scenes_not_runs():
    a = {**BASE, "strategy": "deintegrate", "scene": "a", "acc": 0.1, "fscore": 0.5}
    a2 = {**a, "acc": 0.3}  # the same scene run twice: averaged first (0.2)
    b = {**BASE, "strategy": "deintegrate", "scene": "b", "acc": 0.4, "fscore": 0.7}
    (row,) = aggregate_rows([a, a2, b])
    assert row["acc"] == pytest.approx((0.2 + 0.4) / 2)
    assert row["fscore"] == pytest.approx(0.6)
    assert (row["n_scenes"], row["n_runs"]) == (2, 3)


def test_runs_with_other_method_settings_are_rows_of_their_own():
    cfg = {"name": "neuralrecon", "weights": "default", "threads": 1, "exact_site_removal": True, "model": {"n_vox": None}}
    nr = {**BASE, "method": "neuralrecon"}
    runs = [
        {**nr, "strategy": "deintegrate", "scene": "a", "fscore": 0.5, "method_config": cfg},
        {**nr, "strategy": "deintegrate", "scene": "a", "fscore": 0.3, "method_config": {**cfg, "exact_site_removal": False}},
        {**nr, "strategy": "from_scratch", "scene": "a", "fscore": 0.6, "method_config": {**cfg, "threads": 2}},
        {**nr, "strategy": "from_scratch", "scene": "a", "fscore": 0.2,
         "method_config": {**cfg, "weights": "/x/weights/static.pt", "model": {"n_vox": 16}}},
        {**BASE, "strategy": "deintegrate", "scene": "a", "fscore": 0.9},  # rgbd, no method_config: no label
    ]
    rows = aggregate_rows(runs)
    got = {(r["method"], r["strategy"], r["variant"]): r["fscore"] for r in rows}
    # threads do not make a variant; the differing settings label the rows, paths by their file name
    assert got == {
        ("neuralrecon", "deintegrate", "exact_site_removal=true, model.n_vox=null, weights=default"): 0.5,
        ("neuralrecon", "deintegrate", "exact_site_removal=false, model.n_vox=null, weights=default"): 0.3,
        ("neuralrecon", "from_scratch", "exact_site_removal=true, model.n_vox=null, weights=default"): 0.6,
        ("neuralrecon", "from_scratch", "exact_site_removal=true, model.n_vox=16, weights=static.pt"): 0.2,
        ("rgbd", "deintegrate", ""): 0.9,
    }
    table = format_table(rows)
    assert "From scratch [exact_site_removal=true, model.n_vox=16, weights=static.pt]" in table
    assert "| rgbd | Linear (TSDF) | De-integration |" in table


def test_report_on_a_multirun_dir_writes_table_csv_and_plot(tmp_path, capsys):
    multi = tmp_path / "multirun"
    for i, s in enumerate(STRATS):
        _write_run(multi / f"{i}_rgbd_{s}", s)
    assert cli(["report", str(multi)]) == 0
    printed = capsys.readouterr().out
    md = (multi / "table.md").read_text()
    assert "| rgbd | Linear (TSDF) | No updates |" in md and "**0.596**" in md
    assert "De-integration" in printed
    with (multi / "table.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["strategy"] for r in rows] == list(STRATS)
    assert float(rows[2]["fscore"]) == pytest.approx(0.596)
    png = multi / "fscore_over_time.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000


def test_report_table_2_writes_the_ablation_layout(tmp_path, capsys):
    multi = tmp_path / "multirun"
    for i, s in enumerate(STRATS):
        _write_run(multi / f"{i}_rgbd_{s}", s)
    assert cli(["report", str(multi), "--table", "2"]) == 0
    md = (multi / "table.md").read_text()
    assert "| | **rgbd** (Linear (TSDF)) |" in md
    assert "| (c) | De-integration | **0.596** | 105 | 180 |" in md and "| (d) | From scratch | <u>0.586</u> |" in md
    assert "Acc" not in md  # Table 2 has F-score and latencies only
    with pytest.raises(SystemExit) as exc:  # argparse: a usage error naming the choices
        cli(["report", str(multi), "--table", "3"])
    assert exc.value.code == 2
    assert "invalid choice: 3" in capsys.readouterr().err


def test_report_averages_over_scenes_and_writes_to_out(tmp_path):
    for scene, scale in (("s1", 1.0), ("s2", 3.0)):
        for s in ("no_updates", "deintegrate"):
            _write_run(tmp_path / "runs" / scene / s, s, scene=scene, scale=scale)
    out = tmp_path / "report"
    assert cli(["report", str(tmp_path / "runs" / "s1"), str(tmp_path / "runs" / "s2"), "--out", str(out)]) == 0
    with (out / "table.csv").open() as fh:
        rows = {r["strategy"]: r for r in csv.DictReader(fh)}
    assert float(rows["deintegrate"]["acc"]) == pytest.approx(0.06 * (1 + 3) / 2)
    assert rows["deintegrate"]["n_scenes"] == "2"
    assert "mean over 2 scenes" in (out / "table.md").read_text()


def test_plot_marks_update_events(tmp_path, monkeypatch):
    from livepose.core.commands import report
    from livepose.core.evaluation.rundir import find_runs

    _write_run(tmp_path / "a", "deintegrate", update_ts=(20, 30))
    _write_run(tmp_path / "b", "no_updates", update_ts=(20,))
    runs = find_runs([tmp_path])
    assert {str(r.path.name): r.update_times for r in runs} == {"a": [20, 30], "b": []}  # skipped is not an update
    assert report.plot_fscore_over_time(runs, tmp_path / "p.png") == 2


def test_report_errors_name_the_file(tmp_path, capsys):
    assert cli(["report", str(tmp_path / "nowhere")]) == 1
    assert "nowhere" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert cli(["report", str(tmp_path / "empty")]) == 1
    assert "no metrics.json" in capsys.readouterr().err
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "metrics.json").write_text('{"method": "rgbd",\n "strategy": }')
    assert cli(["report", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "metrics.json" in err and "line 2" in err
    (bad / "metrics.json").write_text('{"method": "rgbd"}')
    assert cli(["report", str(bad)]) == 1
    assert "strategy" in capsys.readouterr().err
    run = _write_run(tmp_path / "badcsv", "deintegrate")
    (run / "checkpoints.csv").write_text("t,fscore,kinds\n10,0.5,new\n20,oops,new\n")
    assert cli(["report", str(run)]) == 1
    err = capsys.readouterr().err
    assert "checkpoints.csv" in err and "line 3" in err and "fscore" in err
    run2 = _write_run(tmp_path / "badevents", "deintegrate")
    (run2 / "events.jsonl").write_text('{"t": 1, "kind": "new"}\n{"t": 2}\n')
    assert cli(["report", str(run2)]) == 1
    err = capsys.readouterr().err
    assert "events.jsonl" in err and "line 2" in err


@pytest.mark.parametrize("field,value,expected", [
    ("fscore", "NaN", "is nan: expected a finite number or null"),
    ("acc", "Infinity", "is inf: expected a finite number or null"),
    ("fscore", "1.7", "must lie in [0, 1]"),
    ("recall", "-0.1", "must lie in [0, 1]"),
    ("chamfer", "-2", "must be >= 0"),
    ("latency_update_ms", "-5", "must be >= 0"),
    ("n_checkpoints", "2.5", "must be a whole number"),
])
def test_impossible_metrics_are_errors_naming_the_field_not_unscored_runs(tmp_path, capsys, field, value, expected):
    """A NaN F-score once read as "unscored" (and an F-score of 1.7 as a score): never silently."""
    run = _write_run(tmp_path / "r", "deintegrate")
    text = (run / "metrics.json").read_text()
    data = json.loads(text)
    data[field] = "__X__"
    (run / "metrics.json").write_text(json.dumps(data).replace('"__X__"', value))
    assert cli(["report", str(run)]) == 1
    err = capsys.readouterr().err
    assert "metrics.json" in err and repr(field) in err and expected in err


@pytest.mark.parametrize("cell,expected", [("nan", "expected a finite number or an empty cell"),
                                           ("inf", "expected a finite number or an empty cell"),
                                           ("1.5", "expected a fraction in [0, 1]")])
def test_impossible_checkpoint_cells_are_errors_naming_line_and_column(tmp_path, capsys, cell, expected):
    run = _write_run(tmp_path / "r", "deintegrate")
    (run / "checkpoints.csv").write_text(f"t,fscore,kinds\n10,0.5,new\n20,{cell},new\n")
    assert cli(["report", str(run)]) == 1
    err = capsys.readouterr().err
    assert "checkpoints.csv" in err and "line 3" in err and "'fscore'" in err and expected in err


def test_old_run_variant_comes_from_hydras_copy_and_an_unreadable_copy_is_named(tmp_path):
    from livepose.core.evaluation.rundir import RunDir

    run = _write_run(tmp_path / "old", "deintegrate")  # metrics.json without method_config
    (run / ".hydra").mkdir()
    (run / ".hydra" / "config.yaml").write_text("method:\n  name: neuralrecon\n  exact_site_removal: true\n")
    assert RunDir.read(run / "metrics.json").metrics["method_config"] == {"name": "neuralrecon", "exact_site_removal": True}
    (run / ".hydra" / "config.yaml").write_text("method: [unclosed\n")
    with pytest.warns(UserWarning, match=r"\.hydra.config\.yaml: cannot read the run's method settings"):
        got = RunDir.read(run / "metrics.json")
    assert "method_config" not in got.metrics and got.metrics["fscore"] == STRATS["deintegrate"][5]


def _swept(strategy: str, scene: str, threshold: float, fscore, **extra) -> dict:
    inputs = {"dataset.name": "synthetic", "dataset.scene": scene, "filter.update_threshold_m": threshold,
              "filter.bundle_size": 9, "method.name": "rgbd", "method.voxel_size": 0.04, "strategy.name": strategy,
              "seed": 0, "n_frames": 40}
    return {**BASE, "dataset": "synthetic", "strategy": strategy, "scene": scene, "fscore": fscore, "acc": fscore,
            "fingerprint_inputs": {**inputs, **extra}}


def test_a_sweep_never_averages_two_settings_and_counts_null_scenes(tmp_path):
    """Item 8: filter.update_threshold_m=0.3,0.45 over two scenes gives two labelled rows per strategy."""
    runs = [_swept(s, scene, th, f) for s in ("no_updates", "deintegrate") for scene, th, f in
            (("room0", 0.3, 0.5), ("room0", 0.45, 0.7), ("room1", 0.3, 0.6), ("room1", 0.45, None))]
    rows = aggregate_rows(runs)
    got = {(r["strategy"], r["variant"]): (r["fscore"], r["n_scenes"], r["n_scored_scenes"], r["unscored_scenes"]) for r in rows}
    assert got == {
        ("no_updates", "filter.update_threshold_m=0.3"): (pytest.approx(0.55), 2, 2, ""),
        ("no_updates", "filter.update_threshold_m=0.45"): (pytest.approx(0.7), 2, 1, "synthetic:room1"),
        ("deintegrate", "filter.update_threshold_m=0.3"): (pytest.approx(0.55), 2, 2, ""),
        ("deintegrate", "filter.update_threshold_m=0.45"): (pytest.approx(0.7), 2, 1, "synthetic:room1"),
    }
    table = format_table(rows)
    assert "De-integration [filter.update_threshold_m=0.45]" in table and "| 1 of 2 |" in table and "| 2 |" in table
    # keys that only tell scenes apart (dataset.*, n_frames) never split a row; a seed sweep does
    seeds = [_swept("deintegrate", scene, 0.45, 0.5, seed=seed, n_frames=40 + i)
             for i, scene in enumerate(("room0", "room1")) for seed in (0, 1)]
    assert sorted(r["variant"] for r in aggregate_rows(seeds)) == ["seed=0", "seed=1"]
    # a scene key that differs within one scene does split (two image sizes of room0)
    sizes = [_swept("deintegrate", "room0", 0.45, 0.5, **{"dataset.height": h}) for h in (120, 240)]
    assert sorted(r["variant"] for r in aggregate_rows(sizes)) == ["dataset.height=120", "dataset.height=240"]


def test_the_report_names_null_scenes_under_the_table(tmp_path):
    for scene, fscore in (("room0", 0.6), ("room1", None)):
        d = tmp_path / "runs" / scene
        d.mkdir(parents=True)
        (d / "metrics.json").write_text(json.dumps(_swept("deintegrate", scene, 0.45, fscore)))
    assert cli(["report", str(tmp_path / "runs")]) == 0
    md = (tmp_path / "runs" / "table.md").read_text()
    assert "| 1 of 2 |" in md and "means over the scenes of each row" in md
    assert "Null metrics (nothing was scored; not averaged, counted in Scenes): rgbd De-integration: 1 run(s) unscored " \
           "(scenes not averaged: synthetic:room1)" in md
    with (tmp_path / "runs" / "table.csv").open() as fh:
        (row,) = list(csv.DictReader(fh))
    assert (row["n_scenes"], row["n_scored_scenes"], row["unscored_scenes"], row["fscore"]) == ("2", "1", "synthetic:room1", "0.6")


def test_the_caption_says_how_the_runs_were_evaluated():
    from livepose.core.commands.report import stride_note

    assert "eval.stride=1, the paper's Eq. 1" in stride_note([{"eval_stride": 1}, {"fingerprint_inputs": {"eval.stride": 1}}])
    assert "eval.stride=4, a fast approximation" in stride_note([{"eval_stride": 4}])
    mixed = stride_note([{"eval_stride": 1}, {"eval_stride": 4}, {"eval_stride": 4}, {}])
    assert "differs between runs: 1 (1 run(s)), 4 (2 run(s)), unknown (1 run(s))" in mixed
    assert stride_note([{"eval_enabled": False}]) == ""


def test_plot_labels_are_unique_markers_differ_by_strategy_and_the_y_range_fits(tmp_path):
    from livepose.core.commands import report
    from livepose.core.evaluation.rundir import find_runs

    _write_run(tmp_path / "a" / "run1", "deintegrate", update_ts=(20, 30))
    _write_run(tmp_path / "b" / "run2", "deintegrate", update_ts=(20,))  # a repeat of the same configuration
    _write_run(tmp_path / "c" / "run3", "reintegrate", update_ts=(30,))
    _write_run(tmp_path / "d" / "run4", "no_updates", update_ts=(20,))
    events = (tmp_path / "d" / "run4" / "events.jsonl").read_text().replace('"kind": "skipped"', '"kind": "skipped", "reason": "strategy"')
    (tmp_path / "d" / "run4" / "events.jsonl").write_text(events)
    curves = report.panel_curves(find_runs([tmp_path]))
    labels = [c.label for c in curves]
    assert len(set(labels)) == len(labels) == 4
    assert labels[:2] == ["No updates", "Re-integration"] and labels[2:] == ["De-integration (run1)", "De-integration (run2)"]
    markers = {c.strategy: c.marker for c in curves}
    assert len(set(markers.values())) == 3  # one symbol per strategy, the same for both de-integration runs
    assert {c.label: [t for t, _ in c.events] for c in curves} == {
        "No updates": [20], "Re-integration": [30], "De-integration (run1)": [20, 30], "De-integration (run2)": [20]}
    lo, hi = report.y_range(curves)
    values = [f for c in curves for f in c.fscores]
    assert 0 <= lo < min(values) and max(values) < hi <= 1 and hi - lo < 0.5  # fitted, not 0..1
    assert report.plot_fscore_over_time(find_runs([tmp_path]), tmp_path / "p.png") == 4


def test_plot_variant_labels_name_the_setting_that_differs(tmp_path):
    from livepose.core.commands import report
    from livepose.core.evaluation.rundir import find_runs

    for name, threshold in (("t1", 0.3), ("t2", 0.45)):
        d = _write_run(tmp_path / name, "deintegrate")
        m = json.loads((d / "metrics.json").read_text())
        m["fingerprint_inputs"] = {"filter.update_threshold_m": threshold}
        (d / "metrics.json").write_text(json.dumps(m))
    labels = [c.label for c in report.panel_curves(find_runs([tmp_path]))]
    assert labels == ["De-integration [filter.update_threshold_m=0.3]", "De-integration [filter.update_threshold_m=0.45]"]


def test_rows_over_different_scenes_are_not_ranked_and_the_caption_says_what_each_lacks(tmp_path):
    """No averaging of what differs: a strategy whose job failed on one scene averages fewer scenes;
    its method's rows are then not ranked against each other, and the caption says why."""
    for scene in ("s1", "s2"):
        for s in ("no_updates", "reintegrate", "deintegrate"):
            if (scene, s) != ("s2", "no_updates"):
                _write_run(tmp_path / "runs" / scene / s, s, scene=scene)
    assert cli(["report", str(tmp_path / "runs")]) == 0
    md = (tmp_path / "runs" / "table.md").read_text()
    table = md.split("\n\n")[0]
    assert "**" not in table and "<u>" not in table
    assert ("Not ranked: rgbd: its rows average different scenes (No updates 1 (lacks dvmvs:s2); Re-integration 2; "
            "De-integration 2), so they are not ranked") in md
    # the same scenes for every row: ranked as before
    assert cli(["report", str(tmp_path / "runs" / "s1"), "--out", str(tmp_path / "s1")]) == 0
    assert "**0.596**" in (tmp_path / "s1" / "table.md").read_text()


def test_the_report_names_job_folders_that_hold_no_result(tmp_path, capsys):
    """No lost runs: failed, killed and failed-again job folders are named under the table and on stderr."""
    sweep = tmp_path / "sweep"
    _write_run(sweep / "ok", "deintegrate")
    (sweep / "ok" / ".hydra").mkdir()
    (sweep / "failed" / ".hydra").mkdir(parents=True)
    (sweep / "failed" / "livepose-error.log").write_text("2026-12-23 10:00:00 ConfigError: eval.max_depth: expected a positive value\n")
    (sweep / "killed" / ".hydra").mkdir(parents=True)
    _write_run(sweep / "again", "no_updates")
    import os
    import time

    log = sweep / "again" / "livepose-error.log"
    log.write_text("2026-12-23 11:00:00 OutputError: disk full\n")
    later = time.time() + 5
    os.utime(log, (later, later))
    assert cli(["report", str(sweep)]) == 0
    md = (sweep / "table.md").read_text()
    assert "Job folders whose last attempt left no result (3):" in md
    assert "not in the table" not in md  # the 'again' folder's older result is in the table
    assert f"{sweep / 'failed'} (failed: 2026-12-23 10:00:00 ConfigError: eval.max_depth: expected a positive value)" in md
    assert f"{sweep / 'killed'} (no metrics.json (killed, still running, or never started))" in md
    assert f"{sweep / 'again'} (its last attempt failed (the older result is used): 2026-12-23 11:00:00 OutputError: disk full)" in md
    assert f"{sweep / 'ok'} (" not in md
    assert "Job folders whose last attempt left no result" in capsys.readouterr().err
    # nothing finished at all: the error names the failed folders too
    only = tmp_path / "only"
    (only / "failed" / ".hydra").mkdir(parents=True)
    (only / "failed" / "livepose-error.log").write_text("x ConfigError: bad\n")
    assert cli(["report", str(only)]) == 1
    err = capsys.readouterr().err
    assert "no metrics.json" in err and f"{only / 'failed'} (failed: x ConfigError: bad)" in err


def test_a_reference_row_over_fewer_scenes_leaves_table_1_ranked_and_says_so_only_in_table_2(tmp_path):
    """Table 1 never ranks its reference rows (from scratch), so one that lacks a scene must not
    make the caption claim the method's rows are not ranked while the online rows are bold;
    Table 2 ranks every row, so there the caption and the missing marks agree."""
    for scene in ("s1", "s2"):
        for s in ("no_updates", "reintegrate", "deintegrate", "from_scratch"):
            if (scene, s) != ("s2", "from_scratch"):
                _write_run(tmp_path / "runs" / scene / s, s, scene=scene)
    assert cli(["report", str(tmp_path / "runs")]) == 0
    md = (tmp_path / "runs" / "table.md").read_text()
    assert "**0.596**" in md.split("\n\n")[0]  # the online rows average the same scenes: ranked
    assert "Not ranked" not in md
    assert cli(["report", "--table", "2", str(tmp_path / "runs"), "--out", str(tmp_path / "t2")]) == 0
    md2 = (tmp_path / "t2" / "table.md").read_text()
    assert "**" not in md2.split("\n\n")[0].replace("**rgbd**", "")
    assert "Not ranked: rgbd: its rows average different scenes" in md2 and "From scratch 1 (lacks dvmvs:s2)" in md2


def test_job_folders_of_other_commands_are_not_lost_runs_and_a_run_given_as_metrics_json_is_checked(tmp_path, capsys):
    """`livepose report outputs` reads outputs/runs and outputs/train alike: a `livepose train`
    folder (Hydra's .hydra says config_name: train) holds no metrics.json by design and is not a
    lost run; a run folder given as its metrics.json is checked like the folder (its last attempt failed)."""
    import os
    import time

    outputs = tmp_path / "outputs"
    run = _write_run(outputs / "runs" / "r1", "deintegrate")
    (run / ".hydra").mkdir()
    (run / ".hydra" / "hydra.yaml").write_text("hydra:\n  job:\n    name: run\n    config_name: run\n")
    train = outputs / "train" / "t1" / ".hydra"
    train.mkdir(parents=True)
    (train / "hydra.yaml").write_text("hydra:\n  job:\n    name: train\n    config_name: train\n")
    killed = outputs / "runs" / "killed" / ".hydra"
    killed.mkdir(parents=True)
    (killed / "hydra.yaml").write_text("hydra:\n  job:\n    name: run\n    config_name: run\n")
    assert cli(["report", str(outputs)]) == 0
    md = (outputs / "table.md").read_text()
    assert "Job folders whose last attempt left no result (1):" in md and str(outputs / "runs" / "killed") in md
    assert str(outputs / "train") not in md
    log = run / "livepose-error.log"
    log.write_text("2026-12-23 11:00:00 ConfigError: holds the finished result of other settings\n")
    later = time.time() + 5
    os.utime(log, (later, later))
    capsys.readouterr()
    assert cli(["report", str(run / "metrics.json"), "--out", str(tmp_path / "one")]) == 0
    assert f"{run} (its last attempt failed" in (tmp_path / "one" / "table.md").read_text()
    assert "its last attempt failed" in capsys.readouterr().err


def test_the_staging_folder_of_a_failed_overwrite_is_not_a_job_folder_of_its_own(tmp_path):
    """An overwrite that failed leaves its partial files in <folder>/.livepose-staging (with a copy of
    .hydra); the folder is named once (its last attempt failed), not its staging folder too."""
    import os
    import time

    run = _write_run(tmp_path / "sweep" / "r1", "deintegrate")
    for hydra in (run / ".hydra", run / ".livepose-staging" / ".hydra"):
        hydra.mkdir(parents=True)
        (hydra / "hydra.yaml").write_text("hydra:\n  job:\n    config_name: run\n")
    (run / ".livepose-staging" / "events.jsonl").write_text("")
    log = run / "livepose-error.log"
    log.write_text("2026-12-23 11:00:00 OutputError: disk full\n")
    later = time.time() + 5
    os.utime(log, (later, later))
    assert cli(["report", str(tmp_path / "sweep")]) == 0
    md = (tmp_path / "sweep" / "table.md").read_text()
    assert "Job folders whose last attempt left no result (1):" in md and ".livepose-staging" not in md


def test_a_job_folder_reached_twice_is_named_once(tmp_path):
    """The runs are read once when two arguments reach the same folder (the sweep and one of its
    jobs, or a symlink to the sweep); so is the list of job folders without a result."""
    sweep = tmp_path / "sweep"
    _write_run(sweep / "ok", "deintegrate")
    (sweep / "failed" / ".hydra").mkdir(parents=True)
    (sweep / "failed" / "livepose-error.log").write_text("x ConfigError: bad\n")
    (tmp_path / "link").symlink_to(sweep, target_is_directory=True)
    assert cli(["report", str(sweep), str(tmp_path / "link"), str(sweep / "failed"), "--out", str(tmp_path / "out")]) == 0
    md = (tmp_path / "out" / "table.md").read_text()
    assert "Job folders whose last attempt left no result (1):" in md and md.count("(failed: x ConfigError: bad)") == 1


def test_a_failed_folder_is_named_with_the_headline_of_its_last_error_not_its_last_line(tmp_path):
    """A multi-line error (a weights file that does not match: one line per problem) is logged as
    is; the report names the folder with that error's first line, not its last problem."""
    job = tmp_path / "sweep" / "job"
    (job / ".hydra").mkdir(parents=True)
    (job / "livepose-error.log").write_text(
        "2026-12-23 10:00:00 ConfigError: eval.max_depth: expected a positive value\n"
        "2026-12-23 11:00:00 DataFormatError: w.pt does not match Net (2 problems):\n  conv.weight: shape\n  fc.bias: missing\n")
    assert cli(["report", str(tmp_path / "sweep")]) == 1  # no run at all: the error names the folder
    from livepose.core.evaluation.rundir import folders_without_result

    ((_, why),) = folders_without_result([tmp_path / "sweep"])
    assert why == "failed: 2026-12-23 11:00:00 DataFormatError: w.pt does not match Net (2 problems):"


def test_a_result_left_in_an_interrupted_overwrites_staging_folder_is_not_a_second_run(tmp_path):
    """An overwrite that died after writing its result into <run>/.livepose-staging must not add a
    second copy of the run to the table (it would weigh that scene's strategy twice, or as another run)."""
    run = _write_run(tmp_path / "sweep" / "a", "deintegrate")
    staged = run / ".livepose-staging"
    staged.mkdir()
    (staged / "metrics.json").write_text((run / "metrics.json").read_text().replace('"fscore": 0.596', '"fscore": 0.1'))
    _write_run(tmp_path / "sweep" / "b", "no_updates")
    assert cli(["report", str(tmp_path / "sweep")]) == 0
    md = (tmp_path / "sweep" / "table.md").read_text()
    assert md.split("\n\n")[1].startswith("2 run(s)") and "0.100" not in md
