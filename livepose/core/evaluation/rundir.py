"""Reading run directories: metrics.json, checkpoints.csv, events.jsonl (written by the runner).

Every reader raises ``DataFormatError`` naming the file (and line) and what was expected.
"""

from __future__ import annotations

import csv
import json
import math
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence

from livepose.core.errors import DataFormatError

__all__ = ["RunDir", "find_runs", "folders_without_result", "last_attempt_failed", "FAILURE_FILE", "RESOLVED", "read_metrics", "read_checkpoints", "read_events"]

#: written into a job's folder when ``livepose run`` fails there (a .log file: the folder stays re-runnable)
FAILURE_FILE = "livepose-error.log"

#: how a line of :data:`FAILURE_FILE` that a later attempt which ended well appended starts (after
#: its time stamp): the failures above it are history, the folder's result is current
RESOLVED = "resolved:"

REQUIRED_METRICS_KEYS = ("method", "strategy")
#: checkpoints.csv columns that hold text, not numbers (unscored: why a checkpoint was not scored)
TEXT_COLUMNS = ("kinds", "unscored")


def read_metrics(path: Path) -> dict[str, Any]:
    """One run's metrics.json as a dict (it must hold a JSON object with method and strategy)."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot be read ({exc})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DataFormatError(f"{path}: line {exc.lineno}: not valid JSON ({exc.msg})") from None
    if not isinstance(data, dict):
        raise DataFormatError(f"{path}: expected a JSON object of run metrics, got {type(data).__name__}")
    missing = [k for k in REQUIRED_METRICS_KEYS if k not in data]
    if missing:
        raise DataFormatError(f"{path}: missing field(s) {missing} (a run's metrics.json names its method and strategy)")
    _check_types(path, data)
    return data


#: metrics.json fields the report reads, and the JSON types each may have
_TEXT_FIELDS = ("method", "strategy", "integration", "dataset", "scene", "posestream", "table2_row")
_NUMBER_FIELDS = ("acc", "comp", "chamfer", "prec", "recall", "fscore", "latency_new_ms", "latency_update_ms",
                  "n_frames", "n_checkpoints", "n_unscored_checkpoints")
_MAPPING_FIELDS = ("method_config", "filter", "fingerprint_inputs")
_UNIT_FIELDS = ("prec", "recall", "fscore")
_COUNT_FIELDS = ("n_frames", "n_checkpoints", "n_unscored_checkpoints")
_NON_NEGATIVE_FIELDS = ("acc", "comp", "chamfer", "latency_new_ms", "latency_update_ms", *_COUNT_FIELDS)
#: checkpoints.csv columns that are fractions in [0, 1]
_UNIT_COLUMNS = ("prec", "recall", "fscore")


def _check_types(path: Path, data: dict[str, Any]) -> None:
    """Each field the report reads has the type it must have (a DataFormatError naming the field otherwise)."""
    for k in _TEXT_FIELDS:
        v = data.get(k)
        if k in REQUIRED_METRICS_KEYS and not (isinstance(v, str) and v):
            raise DataFormatError(f"{path}: field {k!r} must be a non-empty string, got {json.dumps(v)[:60]}")
        if v is not None and not isinstance(v, (str, int)) or isinstance(v, bool):
            raise DataFormatError(f"{path}: field {k!r} must be a string, got {json.dumps(v)[:60]}")
    row = data.get("table2_row")
    if row is not None and not (isinstance(row, str) and 0 < len(row) <= 8 and row.replace("_", "").isalnum()):
        raise DataFormatError(f"{path}: field 'table2_row' must be a short row name such as \"e\" (letters, digits, _), "
                              f"got {json.dumps(row)[:60]}")
    for k in _NUMBER_FIELDS:
        v = data.get(k)
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise DataFormatError(f"{path}: field {k!r} must be a number or null, got {json.dumps(v)[:60]}")
        if v is None:
            continue
        if not math.isfinite(v):  # livepose writes null for a metric it could not compute, never NaN / Infinity
            raise DataFormatError(f"{path}: field {k!r} is {v!r}: expected a finite number or null (a missing metric is "
                                  "null); the file is corrupt or was edited")
        if k in _UNIT_FIELDS and not 0.0 <= v <= 1.0:
            raise DataFormatError(f"{path}: field {k!r} must lie in [0, 1] (a fraction), got {v!r}")
        if k in _NON_NEGATIVE_FIELDS and v < 0:
            raise DataFormatError(f"{path}: field {k!r} must be >= 0 (a distance, a latency or a count), got {v!r}")
        if k in _COUNT_FIELDS and v != int(v):
            raise DataFormatError(f"{path}: field {k!r} must be a whole number, got {v!r}")
    for k in _MAPPING_FIELDS:
        v = data.get(k)
        if v is not None and not isinstance(v, dict):
            raise DataFormatError(f"{path}: field {k!r} must be an object or null, got {json.dumps(v)[:60]}")


def _float(value: str) -> Optional[float]:
    """A CSV cell as a float; "" is None (livepose writes an empty cell for a missing value).

    NaN and infinities are refused (ValueError): the runner never writes them, so they mean a
    corrupt or edited file, and reading them as "unscored" would hide it."""
    if value is None or value == "":
        return None
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(value)
    return v


def read_checkpoints(path: Path) -> list[dict[str, Any]]:
    """checkpoints.csv rows with t (int), fscore etc. (float or None), kinds and unscored (str)."""
    try:
        with path.open(newline="") as fh:
            reader = csv.DictReader(fh)
            if reader.fieldnames is None or "t" not in reader.fieldnames or "fscore" not in reader.fieldnames:
                raise DataFormatError(f"{path}: line 1: expected a CSV header with at least 't' and 'fscore', got {reader.fieldnames}")
            rows = []
            for n, raw in enumerate(reader, start=2):
                row: dict[str, Any] = {}
                for k, v in raw.items():
                    if k in TEXT_COLUMNS or k is None:
                        row[k or "_extra"] = v
                        continue
                    try:
                        row[k] = int(v) if k == "t" else _float(v)
                    except (TypeError, ValueError):
                        raise DataFormatError(f"{path}: line {n}: field {k!r}: expected a finite number or an empty cell, "
                                              f"got {v!r}") from None
                    if k in _UNIT_COLUMNS and row[k] is not None and not 0.0 <= row[k] <= 1.0:
                        raise DataFormatError(f"{path}: line {n}: field {k!r}: expected a fraction in [0, 1], got {v!r}")
                if row.get("t") is None:
                    raise DataFormatError(f"{path}: line {n}: field 't': expected the checkpoint's time step")
                rows.append(row)
            return rows
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot be read ({exc})") from None


def read_events(path: Path) -> list[dict[str, Any]]:
    """events.jsonl: one JSON object per line with at least t and kind."""
    out = []
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot be read ({exc})") from None
    for n, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            ev = json.loads(line)
        except json.JSONDecodeError as exc:
            raise DataFormatError(f"{path}: line {n}: not valid JSON ({exc.msg})") from None
        if not isinstance(ev, dict) or "t" not in ev or "kind" not in ev:
            raise DataFormatError(f"{path}: line {n}: expected a JSON object with 't' and 'kind', got {line[:80]!r}")
        out.append(ev)
    return out


@dataclass
class RunDir:
    """One run directory and what it holds."""

    path: Path
    metrics: dict[str, Any]
    checkpoints: Optional[list[dict[str, Any]]] = None
    events: list[dict[str, Any]] = field(default_factory=list)

    @classmethod
    def read(cls, metrics_path: Path) -> "RunDir":
        run = cls(metrics_path.parent, read_metrics(metrics_path))
        hydra_cfg = metrics_path.parent / ".hydra" / "config.yaml"
        needs = [k for k in ("method_config", "fingerprint_inputs") if k not in run.metrics]
        if needs and hydra_cfg.is_file():  # written before metrics.json held them: hydra's copy of the config
            from omegaconf import OmegaConf

            from livepose.core.provenance import result_inputs

            try:
                node = OmegaConf.load(hydra_cfg)
                method = node.get("method")
                if "method_config" in needs:
                    run.metrics["method_config"] = OmegaConf.to_container(method, resolve=False) if method is not None else None
                if "fingerprint_inputs" in needs:
                    run.metrics["fingerprint_inputs"] = result_inputs(OmegaConf.to_container(node, resolve=False))
            except Exception as exc:  # noqa: BLE001 - the run stays readable; only its variant label is lost
                warnings.warn(f"{hydra_cfg}: cannot read the run's method settings ({type(exc).__name__}: {exc}); "
                              "`livepose report` cannot tell this run from other variants of its method",
                              stacklevel=2)
        ck = metrics_path.parent / "checkpoints.csv"
        if ck.is_file():
            run.checkpoints = read_checkpoints(ck)
        ev = metrics_path.parent / "events.jsonl"
        if ev.is_file():
            run.events = read_events(ev)
        return run

    @property
    def update_times(self) -> list[int]:
        """Time steps with an update event (a de- and re-integration)."""
        return sorted({int(e["t"]) for e in self.events if e.get("kind") == "update"})


def find_runs(dirs: Sequence[str | Path]) -> list[RunDir]:
    """Every run under ``dirs`` (a run directory, or a multirun / any folder above runs).

    Folders whose name starts with a dot are not searched (a run's ``.livepose-staging``
    from an overwrite that did not finish holds a copy of a result, which would count twice).
    """
    paths: list[Path] = []
    for d in dirs:
        p = Path(d)
        if not p.exists():
            raise DataFormatError(f"{p}: no such directory (expected a run or multirun directory)")
        if p.is_file():
            if p.name != "metrics.json":
                raise DataFormatError(f"{p}: expected a run directory or a metrics.json file")
            found = [p]
        else:
            # not under hidden folders: an interrupted overwrite's .livepose-staging holds a second copy of a run
            found = sorted(q for q in p.rglob("metrics.json") if not _hidden_below(q.parent, p))
        paths.extend(q for q in found if q.resolve() not in {x.resolve() for x in paths})
    if not paths:
        raise DataFormatError(f"no metrics.json under {', '.join(str(d) for d in dirs)} (run `livepose run` first)")
    return [RunDir.read(p) for p in paths]


#: how each entry of :data:`FAILURE_FILE` starts (an error's message may go on over more lines)
_ENTRY_START = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d ")


def _last_line(path: Path) -> str:
    """The first line of the last entry of an error log (its time, error type and headline;
    the last line when no line looks like an entry's start)."""
    try:
        lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError as exc:
        return f"(unreadable: {exc})"
    starts = [ln for ln in lines if _ENTRY_START.match(ln)]
    return (starts or lines)[-1][:300] if lines else "(empty)"


def last_attempt_failed(error_log: Path) -> bool:
    """Whether a job's :data:`FAILURE_FILE` ends with a failure (not with a later attempt's :data:`RESOLVED` line)."""
    parts = _last_line(error_log).split(" ", 2)
    return not (len(parts) == 3 and parts[2].startswith(RESOLVED))


def _hidden_below(folder: Path, root: Path) -> bool:
    """Whether a folder below ``root`` is, or lies in, a hidden one (``.livepose-staging``, ``.submitit``)."""
    return any(part.startswith(".") for part in folder.relative_to(root).parts)


_CONFIG_NAME = re.compile(r"^\s*config_name:\s*['\"]?([\w.-]+)", re.MULTILINE)


def _is_run_record(hydra_dir: Path) -> bool:
    """Whether a ``.hydra`` folder records a ``livepose run`` job (its hydra.yaml's config_name is
    ``run``), not another command's (``livepose train`` writes no metrics.json by design);
    True when that cannot be read (a folder is named rather than lost)."""
    try:
        found = _CONFIG_NAME.search((hydra_dir / "hydra.yaml").read_text(errors="replace"))
    except OSError:
        return True
    return found is None or found.group(1) == "run"


def folders_without_result(dirs: Sequence[str | Path]) -> list[tuple[Path, str]]:
    """Job folders under ``dirs`` whose last attempt left no result: (folder, why), sorted.

    Why: a table averages the runs it finds; a job that failed, was killed or is still
    running has no metrics.json and would be missing without a word. A job folder is one
    with Hydra's ``.hydra`` record of a ``livepose run`` job or a :data:`FAILURE_FILE` (a run
    given as its metrics.json: that folder alone); it counts when it has no
    metrics.json, or when its error log is newer than its metrics.json and does not end with
    a :data:`RESOLVED` line (a later attempt failed; the older result is still in the table;
    a skip of the finished run afterwards appends that line).
    """
    folders: set[Path] = set()
    for d in dirs:
        p = Path(d)
        if p.name == "metrics.json" and p.is_file():
            p = p.parent  # a run given as its metrics.json: that folder alone
            if (p / ".hydra").is_dir() or (p / FAILURE_FILE).is_file():
                folders.add(p)
            continue
        if not p.is_dir():
            continue
        # a .hydra under a hidden folder is no job's: an overwrite's staging copy, a launcher's files
        folders.update(q.parent for q in p.rglob(".hydra")
                       if q.is_dir() and not _hidden_below(q.parent, p) and _is_run_record(q))
        folders.update(q.parent for q in p.rglob(FAILURE_FILE) if not _hidden_below(q.parent, p))
        if ((p / ".hydra").is_dir() and _is_run_record(p / ".hydra")) or (p / FAILURE_FILE).is_file():
            folders.add(p)
    out = []
    seen: set[Path] = set()  # a folder reached twice (a symlink, a job below a sweep also given) is named once
    for folder in sorted(folders):
        real = folder.resolve()
        if real in seen:
            continue
        seen.add(real)
        metrics, error = folder / "metrics.json", folder / FAILURE_FILE
        if not metrics.is_file():
            why = f"failed: {_last_line(error)}" if error.is_file() else "no metrics.json (killed, still running, or never started)"
        elif error.is_file() and error.stat().st_mtime_ns > metrics.stat().st_mtime_ns and last_attempt_failed(error):
            why = f"its last attempt failed (the older result is used): {_last_line(error)}"
        else:
            continue
        out.append((folder, why))
    return out
