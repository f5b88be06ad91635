"""``livepose report DIR...``: the paper's Table 1 and an F-score-over-time plot from run directories.

Reads every metrics.json under the given run or multirun directories and writes, in
``--out`` (default: the first DIR):

- table.md and table.csv: one row per (method, integration, strategy) and config
  variant (runs whose result-shaping settings differ, e.g. other weights or another
  ``filter.update_threshold_m``, are rows of their own, labelled with the settings that
  differ), each metric the mean over scenes (runs of one scene are averaged first); per
  method the best value bold and the second underlined, among the online strategies
  (from scratch and perfect de-integration are reference rows, set apart and not
  ranked); ``--table 2``: the paper's Table 2 layout instead (lettered rows, F-score and
  latencies, every row ranked); column Scenes counts the scenes averaged ("1 of 2": a scene with
  null metrics, named below the table, is counted but not averaged); the caption under
  the table says how many runs and scenes, and the evaluation's ``eval.stride`` (1: every
  frame, the paper's Eq. 1; larger: a fast approximation); a method whose rows average
  different scenes is not ranked (the caption names what each row lacks), and job folders
  without a result (failed, killed or unfinished jobs) are named there too;
- fscore_over_time.png: the F-score at each checkpoint (checkpoints.csv) for each
  run, one panel per method and scene, labelled by strategy and the settings that tell the
  panel's runs apart, update events (events.jsonl) marked with one symbol per strategy
  (for no_updates: the updates it ignored), the y-axis fitted to the scores.

The table is printed too.
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections import Counter, OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

from livepose.core.atomic import ensure_dir, replacing, write_text
from livepose.core.errors import DataFormatError
from livepose.core.evaluation.rundir import RunDir, find_runs, folders_without_result
from livepose.core.evaluation.table import (AVERAGED_KEYS, STRATEGY_LABELS, aggregate_rows, format_table, scene_mismatches,
                                            variant_labels)

CSV_COLUMNS = ("method", "integration", "strategy", "variant", *AVERAGED_KEYS, "n_scenes", "n_scored_scenes", "unscored_scenes",
               "n_runs", "n_unscored_runs", "scenes", "table2_row")


def write_csv(rows: Sequence[dict], path: Path) -> None:
    with replacing(path) as tmp, tmp.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_COLUMNS)
        for r in rows:
            w.writerow(["" if r.get(k) is None else (f"{r[k]:.6g}" if isinstance(r.get(k), float) else r[k]) for k in CSV_COLUMNS])


#: the update-event marker of each strategy's curve (plugins' strategies get the fallback)
UPDATE_MARKERS = {"reintegrate": "^", "deintegrate": "v", "from_scratch": "s", "perfect_deintegrate": "D",
                  "no_updates": "x"}
_FALLBACK_MARKERS = ("P", "*", "h", "<", ">")
_LINE_STYLES = ("-", "--", "-.", ":")


@dataclass
class Curve:
    """One run's F-score line in a panel of the plot."""

    label: str
    strategy: str
    ts: list[int]
    fscores: list[float]
    marker: str
    #: (t, F-score) at the update events: the checkpoints where the strategy applied an update
    #: (de-/re-integration, a rebuild) or, for ``no_updates``, ignored one
    events: list[tuple[int, float]] = field(default_factory=list)
    folder: str = ""  # the run folder's name


def panel_curves(group: Sequence[RunDir]) -> list[Curve]:
    """The curves of one panel (runs of one method and scene), in strategy order.

    Labels are the strategy's name plus, in brackets, the settings that tell the panel's runs
    apart (other weights, another threshold, another seed); runs with equal settings (repeats)
    get their folder's name, so no two legend entries are alike.
    """
    order = list(STRATEGY_LABELS)
    group = sorted(group, key=lambda r: (order.index(r.metrics["strategy"]) if r.metrics["strategy"] in order else len(order), str(r.path)))
    variants = variant_labels([r.metrics for r in group])
    curves: list[Curve] = []
    other_markers = iter(_FALLBACK_MARKERS * 10)
    markers: dict[str, str] = {}
    for run, variant in zip(group, variants):
        ck = [c for c in (run.checkpoints or []) if c.get("fscore") is not None]
        if not ck:
            continue
        strategy = str(run.metrics["strategy"])
        label = STRATEGY_LABELS.get(strategy, strategy) + (f" [{variant}]" if variant else "")
        if strategy not in markers:
            markers[strategy] = UPDATE_MARKERS.get(strategy) or next(other_markers)
        ts = [int(c["t"]) for c in ck]
        fs = [float(c["fscore"]) for c in ck]
        if strategy == "no_updates":
            times = {int(e["t"]) for e in run.events if e.get("kind") == "skipped" and e.get("reason") == "strategy"}
        else:
            times = set(run.update_times)
        curves.append(Curve(label, strategy, ts, fs, markers[strategy], [(t, f) for t, f in zip(ts, fs) if t in times],
                            run.path.name))
    same_label: dict[str, list[Curve]] = {}
    for c in curves:
        same_label.setdefault(c.label, []).append(c)
    for label, same in same_label.items():
        names = [c.folder for c in same]
        if len(same) > 1:  # repeats of one configuration: told apart by folder (or by number)
            for i, c in enumerate(same):
                c.label = f"{label} ({names[i]})" if len(set(names)) == len(names) else f"{label} (#{i + 1})"
    return curves


def y_range(curves: Sequence[Curve]) -> tuple[float, float]:
    """A y-range that fits every F-score of the panel with a margin, inside [0, 1]."""
    values = [f for c in curves for f in c.fscores]
    if not values:
        return 0.0, 1.0
    lo, hi = min(values), max(values)
    pad = max(0.02, 0.08 * (hi - lo))
    return max(0.0, lo - pad), min(1.0, hi + pad)


def plot_fscore_over_time(runs: Sequence[RunDir], path: Path) -> int:
    """One panel per (method, dataset, scene), one line per run (strategy); returns the number of lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels: "OrderedDict[tuple[str, str, str], list[RunDir]]" = OrderedDict()
    for run in runs:
        m = run.metrics
        panels.setdefault((str(m.get("method")), str(m.get("dataset", "")), str(m.get("scene", ""))), []).append(run)
    n = max(1, len(panels))
    fig, axes = plt.subplots(n, 1, figsize=(8, 3.4 * n), squeeze=False)
    n_lines = 0
    for ax, (key, group) in zip(axes[:, 0], panels.items()):
        curves = panel_curves(group)
        for i, c in enumerate(curves):
            # line styles differ so that strategies with equal scores stay visible
            (line,) = ax.plot(c.ts, c.fscores, label=c.label, linewidth=1.4, linestyle=_LINE_STYLES[i % len(_LINE_STYLES)])
            n_lines += 1
            if c.events:
                # hollow: the symbols of strategies whose curves coincide stay visible inside each other
                ax.plot([t for t, _ in c.events], [f for _, f in c.events], c.marker, color=line.get_color(),
                        markersize=7, linestyle="none", markeredgewidth=1.4, markerfacecolor="none")
        method, dataset, scene = key
        ax.set_title(f"{method} on {dataset}:{scene}" if dataset else f"{method} on {scene}", fontsize=10)
        ax.set_xlabel("time step (frame)")
        ax.set_ylabel("F-score")
        ax.set_ylim(*y_range(curves))
        ax.grid(alpha=0.3)
        if curves:
            shown = OrderedDict((c.strategy, c.marker) for c in curves if c.events)
            for strategy, marker in shown.items():  # one legend entry per strategy's event marker
                what = "ignored update" if strategy == "no_updates" else "update"
                ax.plot([], [], marker, color="0.35", linestyle="none", markerfacecolor="none", markeredgewidth=1.4,
                        label=f"{what} ({STRATEGY_LABELS.get(strategy, strategy)})")
            ax.legend(fontsize=7, loc="best")
        else:
            ax.text(0.5, 0.5, "no checkpoints.csv with F-scores", ha="center", va="center", transform=ax.transAxes)
    fig.tight_layout()
    with replacing(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return n_lines


def run_stride(metrics: dict) -> Optional[int]:
    """The ``eval.stride`` a run was scored with (metrics.json, else its fingerprint inputs; None: unknown)."""
    value = metrics.get("eval_stride")
    if value is None and isinstance(metrics.get("fingerprint_inputs"), dict):
        value = metrics["fingerprint_inputs"].get("eval.stride")
    try:
        return None if value is None or isinstance(value, bool) else int(value)
    except (TypeError, ValueError):
        return None


def stride_note(runs: Sequence[dict]) -> str:
    """How the runs were evaluated: every frame (the paper's Eq. 1) or every N-th (a fast option)."""
    strides = Counter(run_stride(m) for m in runs if m.get("eval_enabled", True))
    if not strides:
        return ""
    if len(strides) == 1:
        s = next(iter(strides))
        if s == 1:
            return "Evaluation: live ground truth of every frame up to t (eval.stride=1, the paper's Eq. 1)."
        if s is None:
            return "Evaluation: eval.stride not recorded (metrics.json of an older livepose)."
        return (f"Evaluation: every {s}th frame up to t (eval.stride={s}, a fast approximation of the paper's "
                "Eq. 1, which uses every frame).")
    parts = ", ".join(f"{'unknown' if s is None else s} ({n} run(s))" for s, n in sorted(strides.items(), key=lambda kv: (kv[0] is None, kv[0] or 0)))
    return f"Evaluation: eval.stride differs between runs: {parts} (rows with another stride are labelled)."


def missing_note(missing: Sequence[tuple[Path, str]], limit: int = 20) -> str:
    """The line naming the job folders whose last attempt left no result (empty when none)."""
    if not missing:
        return ""
    items = [f"{folder} ({why})" for folder, why in missing[:limit]]
    more = f"; ... and {len(missing) - limit} more" if len(missing) > limit else ""
    # not "not in the table": a folder whose later attempt failed still has its older result there
    return f"Job folders whose last attempt left no result ({len(missing)}): " + "; ".join(items) + more + "."


def table_note(rows: Sequence[dict], n_runs: int, runs: Sequence[dict] = (), missing: Sequence[tuple[Path, str]] = (),
               table: int = 1) -> str:
    """The lines under the table: what was averaged, how the runs were evaluated (``runs``:
    their metrics.json), every row with null metrics, methods whose rows average different
    scenes (not ranked in the layout ``table``), and the job folders that hold no result (``missing``)."""
    scenes = sorted({s for r in rows for s in r["scenes"].split(";")})
    counts = {(r["n_scored_scenes"], r["n_scenes"]) for r in rows}
    if counts == {(1, 1)} and len(scenes) == 1:
        what = f"scene {scenes[0]}"
    elif len(counts) == 1 and next(iter(counts))[0] == next(iter(counts))[1]:
        what = f"mean over {next(iter(counts))[1]} scenes"
    else:
        what = "means over the scenes of each row (column Scenes)"
    note = f"{n_runs} run(s); {what}; metrics in metres, latency per bundle."
    evaluated = stride_note(runs)
    if evaluated:
        note += f"\n{evaluated}"
    nulls = [r for r in rows if r["n_unscored_runs"]]
    if nulls:
        items = [f"{r['method']} {STRATEGY_LABELS.get(r['strategy'], r['strategy'])}"
                 + (f" [{r['variant']}]" if r["variant"] else "") + f": {r['n_unscored_runs']} run(s) unscored"
                 + (f" (scenes not averaged: {r['unscored_scenes'].replace(';', ', ')})" if r["unscored_scenes"] else "")
                 for r in nulls]
        note += "\nNull metrics (nothing was scored; not averaged, counted in Scenes): " + "; ".join(items) + "."
    for line in scene_mismatches(rows, table):
        note += f"\nNot ranked: {line}."
    if missing:
        note += "\n" + missing_note(missing)
    return note


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="livepose report", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dirs", nargs="+", help="run or multirun directories (searched recursively for metrics.json)")
    parser.add_argument("--table", type=int, choices=(1, 2), default=1,
                        help="1: the paper's Table 1 layout (all metrics, online strategies ranked, references apart); "
                             "2: its Table 2 layout (lettered rows per method: F-score and latencies, all rows ranked)")
    parser.add_argument("--out", default=None, help="where to write table.md, table.csv, fscore_over_time.png (default: the first DIR)")
    args = parser.parse_args(argv)
    missing = folders_without_result(args.dirs)
    try:
        runs = find_runs(args.dirs)
    except DataFormatError as exc:
        if missing and str(exc).startswith("no metrics.json"):
            raise DataFormatError(f"{exc}. {missing_note(missing)}") from None
        raise
    out = Path(args.out) if args.out else Path(args.dirs[0])
    if out.is_file():
        out = out.parent
    ensure_dir(out)
    rows = aggregate_rows([r.metrics for r in runs])
    table = format_table(rows, table=args.table)
    note = table_note(rows, len(runs), [r.metrics for r in runs], missing, args.table)
    if missing:
        print(f"livepose report: {missing_note(missing)}", file=sys.stderr)
    write_text(out / "table.md", f"{table}\n\n{note}\n")
    write_csv(rows, out / "table.csv")
    n_lines = plot_fscore_over_time(runs, out / "fscore_over_time.png")
    print(table)
    print()
    print(note)
    print(f"wrote {out / 'table.md'}, {out / 'table.csv'}, {out / 'fscore_over_time.png'} ({n_lines} curve(s))", file=sys.stderr)
    return 0
