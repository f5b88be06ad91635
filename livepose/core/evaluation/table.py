"""The paper's Table 1 from run metrics: one row per (method, strategy), best per method in bold."""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import Any, Iterable, Mapping, Optional, Sequence

from livepose.core.evaluation.metrics import METRIC_KEYS

__all__ = ["COLUMNS", "STRATEGY_LABELS", "aggregate_rows", "format_table", "table_records"]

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
    return text.rsplit("/", 1)[-1] if "/" in text else text


def variant_labels(runs: Sequence[dict[str, Any]]) -> list[str]:
    """Per run, the method settings that tell it from the other runs of its method ('' if none).

    Runs of one method whose ``method_config`` (metrics.json) differ, e.g. other weights
    or ``exact_site_removal=false``, are different rows of the table, labelled with the
    settings that differ (``IGNORED_METHOD_KEYS`` aside). Runs without a method_config
    count as one variant of their own.
    """
    flat = []
    for run in runs:
        cfg = run.get("method_config")
        f = _flatten({k: v for k, v in cfg.items() if k not in IGNORED_METHOD_KEYS}) if isinstance(cfg, Mapping) else {}
        flat.append(f)
    labels = [""] * len(runs)
    by_method: dict[str, list[int]] = {}
    for i, run in enumerate(runs):
        by_method.setdefault(str(run.get("method", "?")), []).append(i)
    missing = object()
    for idx in by_method.values():
        keys = sorted({k for i in idx for k in flat[i]})
        differ = [k for k in keys if len({repr(flat[i].get(k, missing)) for i in idx}) > 1]
        for i in idx:
            labels[i] = ", ".join(f"{k}={_short(flat[i][k])}" for k in differ if k in flat[i])
    return labels


def aggregate_rows(runs: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (method, integration, strategy, variant): the mean over scenes of each metric.

    Runs of the same (dataset, scene) are averaged first, so a scene run twice does not
    weigh double. Runs of one method with other method settings (:func:`variant_labels`)
    are rows of their own, never averaged together. Rows keep the order methods first
    appear in; strategies follow :data:`STRATEGY_LABELS`. Each row also has ``variant``,
    ``n_scenes``, ``n_runs`` and ``scenes``.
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
        row["n_scenes"] = len(per_scene)
        row["n_runs"] = sum(len(v) for v in per_scene.values())
        row["scenes"] = ";".join(f"{d}:{s}" if d else s for d, s in per_scene)
        out.append(row)
    return out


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


def table_records(rows: Sequence[dict[str, Any]]) -> list[list[str]]:
    """The table as strings (header first), without markdown or bold (for table.csv)."""
    out = [[h for h, _, _ in COLUMNS]]
    for r in rows:
        out.append([_cell(k, r.get(k), str(r.get("variant") or "")) for _, k, _ in COLUMNS])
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
    lines = ["| " + " | ".join(h for h, _, _ in COLUMNS) + " |"]
    lines.append("|" + "|".join(":--" if better is None and not key.startswith("latency") else "--:" for _, key, better in COLUMNS) + "|")
    previous = None
    for r in ordered:
        method = str(r.get("method", "?"))
        cells = []
        for _, key, better in COLUMNS:
            text = _cell(key, r.get(key), str(r.get("variant") or ""))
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
