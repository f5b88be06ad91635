"""The paper's Table 1 from run metrics: one row per (method, strategy, config variant), best per method in bold.

Rows never average what differs: runs whose result-shaping config values differ (from
metrics.json's ``fingerprint_inputs``) are rows of their own, labelled with what differs;
only scenes are averaged, and a scene with null metrics is counted, never dropped silently.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import Any, Iterable, Mapping, Optional, Sequence

from livepose.core.evaluation.metrics import METRIC_KEYS

__all__ = ["COLUMNS", "STRATEGY_LABELS", "aggregate_rows", "format_table", "table_records", "variant_labels", "run_inputs",
           "scenes_cell"]

#: (header, key, better) of the Table 1 columns; better is "min", "max" or None (not ranked)
COLUMNS: tuple[tuple[str, str, Optional[str]], ...] = (
    ("Base method", "method", None),
    ("Integration", "integration", None),
    ("Strategy", "strategy", None),
    ("Acc↓", "acc", "min"),
    ("Comp↓", "comp", "min"),
    ("Chamfer↓", "chamfer", "min"),
    ("Prec↑", "prec", "max"),
    ("Recall↑", "recall", "max"),
    ("F-score↑", "fscore", "max"),
    ("Latency new (ms)", "latency_new_ms", None),
    ("Latency update (ms)", "latency_update_ms", None),
)

#: display names of the bundled strategies, in the table's row order
STRATEGY_LABELS = OrderedDict(
    [("no_updates", "No updates"), ("reintegrate", "Re-integration"), ("deintegrate", "De-integration"), ("from_scratch", "From scratch"),
     ("perfect_deintegrate", "Perfect de-integration")]
)

AVERAGED_KEYS = (*METRIC_KEYS, "latency_new_ms", "latency_update_ms")


def _number(value: Any) -> Optional[float]:
    """A finite float, or None for missing / null / NaN values."""
    if value is None or isinstance(value, bool):
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _mean(values: Iterable[Any]) -> Optional[float]:
    vals = [v for v in (_number(x) for x in values) if v is not None]
    return sum(vals) / len(vals) if vals else None


def _strategy_order(name: str) -> tuple[int, str]:
    keys = list(STRATEGY_LABELS)
    return (keys.index(name) if name in keys else len(keys), name)


#: method settings that do not change what a run computes (not a variant of its own)
IGNORED_METHOD_KEYS = ("threads", "train")
#: config keys that may differ between scenes without making another row (the scene is averaged
#: over); they split a row only when they differ between runs of one scene
SCENE_KEY_PREFIXES = ("dataset.", "posestream.file", "n_frames")
#: keys that are columns of their own (method, strategy), never part of a row's label
COLUMN_KEYS = ("method.name", "strategy.name")


def _flatten(node: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(node, Mapping):
        out: dict[str, Any] = {}
        for k, v in node.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: node}


def _short(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        return str(value).lower() if value is not None else "null"
    text = str(value)
    if text.startswith("sha256:"):
        return text[:19]
    return text.rsplit("/", 1)[-1] if "/" in text else text


def run_inputs(run: Mapping[str, Any]) -> dict[str, Any]:
    """The flattened config values of one run that shape its result.

    ``fingerprint_inputs`` (metrics.json of this livepose version), else what older
    metrics.json files hold: ``method_config`` (as ``method.*``, threads and training
    settings left out) and ``filter`` (``filter.*``).
    """
    inputs = run.get("fingerprint_inputs")
    if isinstance(inputs, Mapping):
        return {str(k): v for k, v in inputs.items()}
    out: dict[str, Any] = {}
    cfg = run.get("method_config")
    if isinstance(cfg, Mapping):
        out.update({f"method.{k}": v for k, v in _flatten({k: v for k, v in cfg.items() if k not in IGNORED_METHOD_KEYS}).items()})
    filt = run.get("filter")
    if isinstance(filt, Mapping):
        out.update({f"filter.{k}": v for k, v in _flatten(filt).items()})
    return out


def _is_scene_key(key: str) -> bool:
    return key.startswith(SCENE_KEY_PREFIXES)


def variant_labels(runs: Sequence[dict[str, Any]]) -> list[str]:
    """Per run, the config values that tell it from the other runs ('' if none).

    A key is in the label when its value differs between runs: method settings between
    runs of one method (written without the ``method.`` prefix, e.g. other weights or
    ``exact_site_removal=false``), every other result-shaping key (filter, eval, pose
    stream, seed, max_frames ...) between any two runs, and the scene's own keys
    (:data:`SCENE_KEY_PREFIXES`) between runs of one scene. Runs whose labels differ are
    rows of their own in :func:`aggregate_rows`, never averaged together.
    """
    flat = [{k: v for k, v in run_inputs(run).items() if k not in COLUMN_KEYS} for run in runs]
    missing = object()

    def differs(idx: list[int], key: str) -> bool:
        return len({repr(flat[i].get(key, missing)) for i in idx}) > 1

    by_method: dict[str, list[int]] = {}
    by_scene: dict[tuple[str, str], list[int]] = {}
    for i, run in enumerate(runs):
        by_method.setdefault(str(run.get("method", "?")), []).append(i)
        by_scene.setdefault((str(run.get("dataset", "")), str(run.get("scene", ""))), []).append(i)
    everyone = list(range(len(runs)))
    all_keys = sorted({k for f in flat for k in f})
    general = [k for k in all_keys if not k.startswith("method.") and not _is_scene_key(k) and differs(everyone, k)]
    scene_keys = [k for k in all_keys if _is_scene_key(k) and any(differs(idx, k) for idx in by_scene.values())]
    labels = [""] * len(runs)
    for idx in by_method.values():
        method_keys = [k for k in all_keys if k.startswith("method.") and differs(idx, k)]
        for i in idx:
            parts = [f"{k[len('method.'):]}={_short(flat[i][k])}" for k in method_keys if k in flat[i]]
            parts += [f"{k}={_short(flat[i][k])}" for k in (*general, *scene_keys) if k in flat[i]]
            labels[i] = ", ".join(parts)
    return labels


def _scene_name(dataset: str, scene: str) -> str:
    return f"{dataset}:{scene}" if dataset else scene


def aggregate_rows(runs: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (method, integration, strategy, variant): the mean over scenes of each metric.

    Runs of the same (dataset, scene) are averaged first, so a scene run twice does not
    weigh double. Runs whose config differs (:func:`variant_labels`) are rows of their own,
    never averaged together. A scene with null metrics (an unscored run) is not averaged
    but counted: ``n_scenes`` is every scene of the row, ``n_scored_scenes`` those with an
    F-score, ``unscored_scenes`` names the others. Rows keep the order methods first appear
    in; strategies follow :data:`STRATEGY_LABELS`. Each row also has ``variant``, ``n_runs``
    and ``scenes``.
    """
    groups: "OrderedDict[tuple[str, str, str, str], OrderedDict[tuple[str, str], list[dict]]]" = OrderedDict()
    for run, variant in zip(runs, variant_labels(runs)):
        key = (str(run.get("method", "?")), str(run.get("integration", "") or ""), str(run.get("strategy", "?")), variant)
        scene = (str(run.get("dataset", "")), str(run.get("scene", "")))
        groups.setdefault(key, OrderedDict()).setdefault(scene, []).append(run)
    method_order = list(OrderedDict.fromkeys(k[0] for k in groups))
    out = []
    for key in sorted(groups, key=lambda k: (method_order.index(k[0]), k[1], _strategy_order(k[2]), k[3])):
        per_scene = groups[key]
        row: dict[str, Any] = {"method": key[0], "integration": key[1], "strategy": key[2], "variant": key[3]}
        for k in AVERAGED_KEYS:
            row[k] = _mean(_mean(r.get(k) for r in scene_runs) for scene_runs in per_scene.values())
        unscored = [_scene_name(*scene) for scene, scene_runs in per_scene.items()
                    if _mean(r.get("fscore") for r in scene_runs) is None]
        null_runs = sum(_number(r.get("fscore")) is None for scene_runs in per_scene.values() for r in scene_runs)
        row["n_scenes"] = len(per_scene)
        row["n_scored_scenes"] = len(per_scene) - len(unscored)
        row["unscored_scenes"] = ";".join(unscored)
        row["n_unscored_runs"] = null_runs
        row["n_runs"] = sum(len(v) for v in per_scene.values())
        row["scenes"] = ";".join(_scene_name(d, s) for d, s in per_scene)
        out.append(row)
    return out


def scenes_cell(row: Mapping[str, Any]) -> str:
    """``2``, or ``1 of 2`` when a scene of the row has null metrics (not averaged)."""
    n, scored = row.get("n_scenes"), row.get("n_scored_scenes", row.get("n_scenes"))
    if n is None:
        return ""
    return str(n) if scored == n else f"{scored} of {n}"


def _cell(key: str, value: Any, variant: str = "") -> str:
    v = _number(value)
    if key in ("method", "integration", "strategy"):
        if key == "strategy":
            label = STRATEGY_LABELS.get(str(value), str(value))
            return f"{label} [{variant}]" if variant else label
        return "" if value is None else str(value)
    if v is None:
        return "–"
    if key.startswith("latency"):
        return f"{v:,.0f}"
    return f"{v:.3f}"


def _columns(rows: Sequence[dict[str, Any]]) -> tuple[tuple[str, str, Optional[str]], ...]:
    """:data:`COLUMNS`, plus "Scenes" when the rows are means over scenes (:func:`aggregate_rows`)."""
    return (*COLUMNS, ("Scenes", "n_scenes", None)) if any("n_scenes" in r for r in rows) else COLUMNS


def table_records(rows: Sequence[dict[str, Any]]) -> list[list[str]]:
    """The table as strings (header first), without markdown or bold (for table.csv)."""
    columns = _columns(rows)
    out = [[h for h, _, _ in columns]]
    for r in rows:
        out.append([scenes_cell(r) if k == "n_scenes" else _cell(k, r.get(k), str(r.get("variant") or "")) for _, k, _ in columns])
    return out


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    """A markdown table in the layout of the paper's Table 1.

    ``rows``: dicts with method, integration, strategy, acc, comp, chamfer, prec, recall,
    fscore, latency_new_ms, latency_update_ms (metrics.json contents or
    :func:`aggregate_rows` output; missing values print as "–"). Rows of the same method
    are kept together; within a method of two rows or more the best value of each metric
    column is bold (values equal as printed all bold). Method and integration are printed on the first row
    of each method only, as the paper's merged cells are.
    """
    method_order = list(OrderedDict.fromkeys(str(r.get("method", "?")) for r in rows))
    ordered = sorted(rows, key=lambda r: (method_order.index(str(r.get("method", "?"))), _strategy_order(str(r.get("strategy", ""))),
                                          str(r.get("variant") or "")))
    best: dict[tuple[str, str], float] = {}
    for method in method_order:
        group = [r for r in ordered if str(r.get("method", "?")) == method]
        if len(group) < 2:
            continue
        for _, key, better in COLUMNS:
            if better is None:
                continue
            vals = [v for v in (_number(r.get(key)) for r in group) if v is not None]
            if vals:
                best[(method, key)] = min(vals) if better == "min" else max(vals)
    columns = _columns(rows)
    lines = ["| " + " | ".join(h for h, _, _ in columns) + " |"]
    lines.append("|" + "|".join(":--" if better is None and not key.startswith(("latency", "n_scenes")) else "--:"
                                for _, key, better in columns) + "|")
    previous = None
    for r in ordered:
        method = str(r.get("method", "?"))
        cells = []
        for _, key, better in columns:
            text = scenes_cell(r) if key == "n_scenes" else _cell(key, r.get(key), str(r.get("variant") or ""))
            if key in ("method", "integration") and method == previous:
                text = ""
            b = best.get((method, key))
            v = _number(r.get(key))
            if b is not None and v is not None and _cell(key, v) == _cell(key, b):  # ties as printed
                text = f"**{text}**"
            cells.append(text)
        lines.append("| " + " | ".join(cells) + " |")
        previous = method
    return "\n".join(lines)
