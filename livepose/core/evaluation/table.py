"""The paper's Tables 1 and 2 from run metrics: a row per (method, strategy, config variant), best bold, second underlined.

Rows never average what differs: runs whose result-shaping config values differ (from
metrics.json's ``fingerprint_inputs``) are rows of their own, labelled with what differs;
only scenes are averaged, and a scene with null metrics is counted, never dropped silently.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import Any, Iterable, Mapping, Optional, Sequence

from livepose.core.evaluation.metrics import METRIC_KEYS

__all__ = ["COLUMNS", "TABLE2_COLUMNS", "scored_scenes", "scene_mismatches", "REFERENCE_STRATEGIES", "STRATEGY_LABELS", "aggregate_rows", "format_table", "table_records", "variant_labels", "run_inputs",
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
    if isinstance(inputs, Mapping):  # less keys an older livepose recorded that no longer shape results (device)
        from livepose.core.provenance import without_non_result_keys

        return {str(k): v for k, v in without_non_result_keys(inputs).items()}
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
        paper_rows = {r.get("table2_row") for scene_runs in per_scene.values() for r in scene_runs}
        row["table2_row"] = next(iter(paper_rows)) if len(paper_rows) == 1 else None  # the paper's Table 2 letter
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


#: strategies that are references (upper bounds), not online strategies: Table 1 sets them
#: apart below a method's online rows and does not rank them (the paper's Table 1 has none;
#: its Table 2 ranks from scratch beside learned de-integration, and so does ``table=2``)
REFERENCE_STRATEGIES = ("from_scratch", "perfect_deintegrate")

#: (header, key, better) of the paper's Table 2 (the ablation layout): a row label, F-score, latencies
TABLE2_COLUMNS: tuple[tuple[str, str, Optional[str]], ...] = (
    ("", "letter", None),
    ("Method", "strategy", None),
    ("F-score↑", "fscore", "max"),
    ("Latency new (ms)", "latency_new_ms", None),
    ("Latency update (ms)", "latency_update_ms", None),
)


def scored_scenes(row: Mapping[str, Any]) -> Optional[frozenset]:
    """The scenes a row's means are taken over (:func:`aggregate_rows` rows; None for a single run's metrics)."""
    if "scenes" not in row:
        return None
    unscored = set(filter(None, str(row.get("unscored_scenes") or "").split(";")))
    return frozenset(s for s in str(row["scenes"]).split(";") if s and s not in unscored)


def scene_mismatches(rows: Sequence[Mapping[str, Any]], table: int = 1) -> list[str]:
    """Per method whose ranked rows average different scenes: a sentence naming each row's count and what it lacks.

    Why: the ranks compare means, and a mean over 98 scenes is not comparable with one over
    100 (a failed job, a scene one strategy could not score); such a method's rows are not ranked.
    ``table``: the layout the rows are printed in; Table 1 never ranks its reference rows
    (:data:`REFERENCE_STRATEGIES`), so they do not count there, Table 2 ranks every row.
    """
    out = []
    if table == 1:
        rows = [r for r in rows if str(r.get("strategy", "")) not in REFERENCE_STRATEGIES]
    for method in OrderedDict.fromkeys(str(r.get("method", "?")) for r in rows):
        group = [r for r in rows if str(r.get("method", "?")) == method and scored_scenes(r) is not None]
        sets = [scored_scenes(r) for r in group]
        if len(set(sets)) <= 1:
            continue
        union = frozenset().union(*sets)
        parts = []
        for r, have in zip(group, sets):
            label = STRATEGY_LABELS.get(str(r.get("strategy")), str(r.get("strategy"))) + (f" [{r['variant']}]" if r.get("variant") else "")
            lacks = sorted(union - have)
            parts.append(f"{label} {len(have)}" + (f" (lacks {', '.join(lacks[:5])}{' ...' if len(lacks) > 5 else ''})" if lacks else ""))
        out.append(f"{method}: its rows average different scenes ({'; '.join(parts)}), so they are not ranked; "
                   "run the missing jobs, or report the folders of the common scenes")
    return out


def _ranks(group: Sequence[dict[str, Any]], columns) -> dict[tuple[int, str], int]:
    """(row id, key) -> 1 (best) or 2 (second best) per ranked column; ties as printed share a rank.

    Nothing is ranked in a group of fewer than two rows; a second best exists only when at
    least two distinct printed values do.
    """
    out: dict[tuple[int, str], int] = {}
    if len(group) < 2 or len({s for s in (scored_scenes(r) for r in group) if s is not None}) > 1:
        return out  # rows that average different scenes are not ranked (table_note says why)
    for _, key, better in columns:
        if better is None:
            continue
        printed = {}
        for r in group:
            v = _number(r.get(key))
            if v is not None:
                printed.setdefault(_cell(key, v), v)
        order = sorted(printed, key=lambda text: printed[text], reverse=(better == "max"))
        for r in group:
            v = _number(r.get(key))
            if v is None:
                continue
            text = _cell(key, v)
            if order and text == order[0]:
                out[(id(r), key)] = 1
            elif len(order) > 1 and text == order[1]:
                out[(id(r), key)] = 2
    return out


def _marked(text: str, rank: Optional[int]) -> str:
    """Bold for the best, underlined for the second best (the paper's first / second cells)."""
    if rank == 1:
        return f"**{text}**"
    if rank == 2:
        return f"<u>{text}</u>"
    return text


def _ordered(rows: Sequence[dict[str, Any]]) -> tuple[list[str], list[dict[str, Any]]]:
    method_order = list(OrderedDict.fromkeys(str(r.get("method", "?")) for r in rows))
    ordered = sorted(rows, key=lambda r: (method_order.index(str(r.get("method", "?"))), _strategy_order(str(r.get("strategy", ""))),
                                          str(r.get("variant") or "")))
    return method_order, ordered


def format_table(rows: Sequence[dict[str, Any]], table: int = 1) -> str:
    """A markdown table in the layout of the paper's Table 1 (``table=1``) or Table 2 (``table=2``).

    ``rows``: dicts with method, integration, strategy, acc, comp, chamfer, prec, recall,
    fscore, latency_new_ms, latency_update_ms (metrics.json contents or
    :func:`aggregate_rows` output; missing values print as "–").

    Table 1: rows of the same method are kept together, the online strategies first; per
    method and metric column the best value is bold and the second best underlined
    (``<u>..</u>``), among the online rows only (values equal as printed share the mark).
    The reference rows (:data:`REFERENCE_STRATEGIES`: from scratch, perfect de-integration)
    follow, labelled "(reference)" and never marked. Method and integration are printed
    on the first row of each method only, as the paper's merged cells are.

    Table 2: a heading row per method, then one lettered row per (strategy, variant) with
    F-score and latencies; within each method the best F-score is bold and the second
    underlined, every row competing (the paper's (b) from scratch is the upper bound there).
    A row run as one of the paper's rows (``experiment=table2``: metrics.json ``table2_row``)
    keeps the paper's letter and comes first, in letter order; the others are lettered in turn.
    """
    if table == 2:
        return _format_table2(rows)
    if table != 1:
        raise ValueError(f"table: expected 1 or 2, got {table!r}")
    method_order, ordered = _ordered(rows)
    online = [r for r in ordered if str(r.get("strategy", "")) not in REFERENCE_STRATEGIES]
    reference = [r for r in ordered if str(r.get("strategy", "")) in REFERENCE_STRATEGIES]
    ranks: dict[tuple[int, str], int] = {}
    for method in method_order:
        ranks.update(_ranks([r for r in online if str(r.get("method", "?")) == method], COLUMNS))
    ordered = [r for m in method_order for part in (online, reference) for r in part if str(r.get("method", "?")) == m]
    columns = _columns(rows)
    lines = ["| " + " | ".join(h for h, _, _ in columns) + " |"]
    lines.append("|" + "|".join(":--" if better is None and not key.startswith(("latency", "n_scenes")) else "--:"
                                for _, key, better in columns) + "|")
    previous = None
    for r in ordered:
        method = str(r.get("method", "?"))
        is_reference = str(r.get("strategy", "")) in REFERENCE_STRATEGIES
        cells = []
        for _, key, better in columns:
            text = scenes_cell(r) if key == "n_scenes" else _cell(key, r.get(key), str(r.get("variant") or ""))
            if key in ("method", "integration") and method == previous:
                text = ""
            if key == "strategy" and is_reference:
                text = f"{text} (reference)"
            cells.append(_marked(text, ranks.get((id(r), key))))
        lines.append("| " + " | ".join(cells) + " |")
        previous = method
    return "\n".join(lines)


def _format_table2(rows: Sequence[dict[str, Any]]) -> str:
    method_order, ordered = _ordered(rows)
    with_scenes = any("n_scenes" in r for r in rows)
    columns = (*TABLE2_COLUMNS, ("Scenes", "n_scenes", None)) if with_scenes else TABLE2_COLUMNS
    lines = ["| " + " | ".join(h for h, _, _ in columns) + " |"]
    lines.append("|" + "|".join(":--" if key in ("letter", "strategy") else "--:" for _, key, _ in columns) + "|")
    letter = 0
    for method in method_order:
        group = [r for r in ordered if str(r.get("method", "?")) == method]
        # rows run as a paper row (experiment=table2, +table2_row=e) keep its letter and order
        group.sort(key=lambda r: (0, str(r["table2_row"])) if r.get("table2_row") else (1, ""))
        ranks = _ranks(group, columns)
        integration = next((str(r.get("integration")) for r in group if r.get("integration")), "")
        heading = f"**{method}**" + (f" ({integration})" if integration else "")
        lines.append("| | " + heading + " |" + " |" * (len(columns) - 2))
        for r in group:
            cells = []
            for _, key, _ in columns:
                if key == "letter" and r.get("table2_row"):
                    text = f"({r['table2_row']})"
                elif key == "letter":
                    text = f"({chr(ord('a') + letter)})" if letter < 26 else f"({letter + 1})"
                elif key == "n_scenes":
                    text = scenes_cell(r)
                else:
                    text = _cell(key, r.get(key), str(r.get("variant") or ""))
                cells.append(_marked(text, ranks.get((id(r), key))))
            lines.append("| " + " | ".join(cells) + " |")
            letter += 1
    return "\n".join(lines)
