"""``livepose run``'s work: replay a dataset and its pose stream through an OnlineSession.

The replay is a thin loop over the live session API: at time step t the frame t arrives
(as a :class:`LazyFrame`: only keyframes are read or rendered)
with its own online estimate, the estimates the SLAM system issued at t for earlier
frames become pose updates, the session steps, and when the scheduler issued a bundle
(a *checkpoint*: a new bundle, an update, or an update the strategy ignores; see
:attr:`Event.issued`) the evaluator scores the current mesh. All strategies are
therefore scored at the same time steps. Everything is written to the run
directory as it happens (events.jsonl, checkpoints.csv), the summary at the end
(metrics.json, mesh_final.ply, gt_final.ply).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import time
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

from livepose.core import plugins
from livepose.core.config import get, to_plain
from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.scheduler import Event, LazyFrame, OnlineSession, make_strategy

__all__ = ["run_online", "CHECKPOINT_FILE", "METRIC_KEYS"]

log = logging.getLogger("livepose.run")

CHECKPOINT_FILE = "session.ckpt"
METRIC_KEYS = ("acc", "comp", "chamfer", "prec", "recall", "fscore")
_RESUME_FORMAT = "livepose-run-1"
_CSV_HEAD = ["t", "kinds", "n_new", "n_update", "latency_ms"]


def _estimates_by_step(stream: Any, n: int) -> dict[int, dict[int, np.ndarray]]:
    """{t: {frame: 4x4 camera-to-world}} for t < n and frames < n (later ones are cut off)."""
    out: dict[int, dict[int, np.ndarray]] = {}
    for t, poses in stream.events():
        if t >= n:
            break
        kept = {f: p for f, p in poses.items() if f < n}
        if kept:
            out.setdefault(int(t), {}).update(kept)
    return out


#: ``align_gravity=auto`` leaves a scene whose estimated up is this close to +z as it is
AUTO_ALIGN_DEGREES = 10.0


def _align_gravity(mode: Any, method_spec: Any, dataset: Any, stream: Any) -> tuple[Any, Any]:
    """Re-express the dataset's ground truth and every stream estimate in a z-up world.

    ``mode``: true | false | auto (align when the method is ``z_up`` and the scene's up is
    more than :data:`AUTO_ALIGN_DEGREES` off +z). The stream is made from the original
    dataset first, so a simulated stream carries the same physical errors with and
    without alignment; up comes from the GT poses, or from the stream's estimates when
    the dataset has none.
    """
    from livepose.core.datasets.aligned import GravityAligned, estimate_up, rotation_to_z_up, transform_poses
    from livepose.core.posestream.stream import PoseStream

    if mode not in (True, False, "auto"):
        raise ConfigError(f"align_gravity: expected true, false or auto, got {mode!r}")
    if mode is False or (mode == "auto" and not method_spec.z_up):
        if mode is False and method_spec.z_up:
            _warn_if_not_z_up(method_spec, dataset, stream)
        return dataset, stream
    gt = dataset.gt_poses
    if np.isfinite(gt).all(axis=(1, 2)).sum() >= 3:
        up = estimate_up(gt, f"{dataset.describe()} ground-truth poses")
    else:
        up = estimate_up(stream.poses, "the pose stream's estimates")
    angle = math.degrees(math.acos(float(np.clip(up[2], -1.0, 1.0))))
    if mode == "auto" and angle <= AUTO_ALIGN_DEGREES:
        return dataset, stream
    T = rotation_to_z_up(up)
    log.info("align_gravity=%s: up %s -> +z (rotation %.1f deg)", mode, np.round(up, 3).tolist(), angle)
    aligned = PoseStream(stream.issued, stream.frame, transform_poses(T, stream.poses),
                         dict(stream.meta, align_gravity=T.tolist()))
    return GravityAligned(dataset, T), aligned


def _warn_if_not_z_up(method_spec: Any, dataset: Any, stream: Any) -> None:
    """align_gravity=false with a z-up method: say so when the scene's up is not +z."""
    from livepose.core.datasets.aligned import estimate_up
    from livepose.core.errors import LiveposeError

    gt = dataset.gt_poses
    try:
        up = estimate_up(gt if np.isfinite(gt).all(axis=(1, 2)).sum() >= 3 else stream.poses, dataset.describe())
    except LiveposeError:
        return
    angle = math.degrees(math.acos(float(np.clip(up[2], -1.0, 1.0))))
    if angle > AUTO_ALIGN_DEGREES:
        log.warning("method=%s expects a z-up world, but the scene's up is %s (%.0f deg off +z) and align_gravity=false; "
                    "align_gravity=auto (or true) rotates the scene", method_spec.name, np.round(up, 3).tolist(), angle)


def _is_aligned(dataset: Any) -> bool:
    from livepose.core.datasets.aligned import GravityAligned

    return isinstance(dataset, GravityAligned)


def _mean(values: list[float]) -> Optional[float]:
    return float(np.mean(values)) if values else None


def _make_evaluator(cfg: Any, dataset: Any):
    """The OnlineEvaluator, or None when ``eval.enabled`` is false."""
    if not get(cfg, "eval.enabled", True):
        return None
    from livepose.core.evaluation import OnlineEvaluator

    return OnlineEvaluator(get(cfg, "eval"), dataset)


def _resume_path(value: Any) -> Path:
    path = Path(str(value))
    if path.is_dir():
        path = path / CHECKPOINT_FILE
    if not path.is_file():
        raise DataFormatError(f"resume={value}: no session checkpoint there (expected a file or a run directory with {CHECKPOINT_FILE})")
    return path


def _identity(cfg: Any, dataset: Any, n: int) -> dict[str, Any]:
    """What a resumed run must share with the saved one."""
    return {
        "method": to_plain(get(cfg, "method")),
        "strategy": to_plain(get(cfg, "strategy")),
        "filter": to_plain(get(cfg, "filter")),
        "posestream": to_plain(get(cfg, "posestream")),
        "eval": to_plain(get(cfg, "eval")),
        "dataset": get(cfg, "dataset.name"),
        "scene": getattr(dataset, "scene", ""),
        "n_frames": n,
        "align_gravity": get(cfg, "align_gravity", "auto"),
    }


def run_online(cfg: Any, out_dir: str | os.PathLike, on_step: Optional[Callable[[int, list[Event]], None]] = None) -> dict[str, Any]:
    """Run one online reconstruction + evaluation; write the run directory; return metrics.json's dict.

    Args:
        cfg: the composed ``run`` config (dataset, posestream, method, strategy, filter, eval,
            max_frames, resume, checkpoint_every, save_meshes, seed).
        out_dir: the run directory.
        on_step: called as ``on_step(t, events)`` after every time step (progress hooks;
            tests raise from it to kill a run mid-way).
    """
    wall_start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    seed = int(get(cfg, "seed", 0) or 0)
    np.random.seed(seed)
    try:
        import torch

        torch.manual_seed(seed)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass

    max_frames = get(cfg, "max_frames")
    if max_frames is not None and (isinstance(max_frames, bool) or not isinstance(max_frames, int) or max_frames < 1):
        raise ConfigError(f"max_frames: expected null or an integer >= 1, got {max_frames!r}")
    resume = get(cfg, "resume")
    if resume:
        _resume_path(resume)  # fail before any data is read
    for group in ("dataset", "posestream", "method", "strategy"):
        if not get(cfg, f"{group}.name"):
            raise ConfigError(f"{group}.name is missing: pick one with {group}=<name>")
    from livepose.core.datasets import open_dataset

    dataset = open_dataset(get(cfg, "dataset"))  # dataset.poses override and the pose-convention checks
    method_name = str(get(cfg, "method.name"))
    method_spec = plugins.get_method(method_name)
    if method_spec.needs_depth and not dataset.has_depth:
        raise ConfigError(f"method={method_name} needs sensor depth, but dataset {dataset.describe()} has none")
    stream = plugins.get_posestream(str(get(cfg, "posestream.name"))).make(get(cfg, "posestream"), dataset)
    dataset, stream = _align_gravity(get(cfg, "align_gravity", "auto"), method_spec, dataset, stream)
    strategy = make_strategy(get(cfg, "strategy"))
    parts = method_spec.build(get(cfg, "method"))
    parts.info.setdefault("name", method_name)
    session = OnlineSession(parts, strategy, get(cfg, "filter"))

    n = len(dataset) if max_frames is None else min(len(dataset), max_frames)
    estimates = _estimates_by_step(stream, n)
    if get(cfg, "warmup", True):
        _warm_up(parts, dataset, estimates, n)
    evaluator = _make_evaluator(cfg, dataset)
    identity = _identity(cfg, dataset, n)

    events: list[dict[str, Any]] = []
    rows: list[dict[str, Any]] = []
    start_t = 0
    wall_before = 0.0
    if resume:
        import torch

        path = _resume_path(resume)
        try:
            saved = torch.load(path, map_location="cpu", weights_only=False)
        except Exception as exc:  # noqa: BLE001
            raise DataFormatError(f"{path}: cannot read the session checkpoint: {exc}") from exc
        if not isinstance(saved, dict) or saved.get("format") != _RESUME_FORMAT:
            raise DataFormatError(f"{path}: not a livepose run checkpoint (expected format {_RESUME_FORMAT!r})")
        diff = sorted(k for k in identity if saved["identity"].get(k) != identity[k])
        if diff:
            raise ConfigError(
                f"resume={resume}: the checkpoint was written by a run with other settings for {diff}: "
                + "; ".join(f"{k}: saved {saved['identity'].get(k)!r}, now {identity[k]!r}" for k in diff)
            )
        session.load_state_dict(saved["session"], source=str(path))
        if evaluator is not None:
            evaluator.load_state_dict(saved["evaluator"])
        events, rows = list(saved["events"]), list(saved["rows"])
        start_t, wall_before = int(saved["t"]) + 1, float(saved["wall_s"])
        log.info("resumed %s at time step %d", path, start_t)

    events_path, csv_path = out / "events.jsonl", out / "checkpoints.csv"
    with events_path.open("w") as fh:
        for e in events:
            fh.write(json.dumps(e) + "\n")
    csv_fields = list(_CSV_HEAD)
    if rows:
        csv_fields += [k for k in rows[0] if k not in csv_fields]
    _write_csv(csv_path, csv_fields, rows)

    checkpoint_every = int(get(cfg, "checkpoint_every", 0) or 0)
    label = f"{method_name}/{strategy.name}"
    log.info("%s on %s: %d frames, stream %s", label, dataset.describe(), n, get(cfg, "posestream.name"))
    from tqdm import tqdm

    progress = tqdm(range(start_t, n), total=n, initial=start_t, desc=label, unit="frame", mininterval=1.0, dynamic_ncols=True)
    with events_path.open("a") as events_fh:
        for t in progress:
            issued = dict(estimates.get(t, {}))
            session.add_frame(LazyFrame(t, lambda t=t: dataset[t]), issued.pop(t, None))
            session.update_poses(issued)
            step_events = session.step()
            for e in step_events:
                d = e.to_dict()
                events.append(d)
                events_fh.write(json.dumps(d) + "\n")
            events_fh.flush()
            issued_events = [e for e in step_events if e.issued]
            if issued_events:
                row: dict[str, Any] = {
                    "t": t,
                    "kinds": ";".join(sorted({e.kind for e in issued_events})),
                    "n_new": sum(e.kind == "new" for e in issued_events),
                    "n_update": sum(e.kind == "update" for e in issued_events),
                    "latency_ms": sum(e.latency_ms for e in issued_events),
                }
                if evaluator is not None:
                    scored = evaluator.checkpoint(t, session.mesh(), session.current_poses(t + 1))
                    row.update(scored or {})
                    progress.set_postfix(fscore=f"{row.get('fscore', float('nan')):.3f}", refresh=False)
                if len(row) > len(csv_fields) or any(k not in csv_fields for k in row):
                    csv_fields += [k for k in row if k not in csv_fields]
                rows.append(row)
                _write_csv(csv_path, csv_fields, rows)
            if checkpoint_every > 0 and (t + 1) % checkpoint_every == 0 and t + 1 < n:
                _save_run_checkpoint(out / CHECKPOINT_FILE, session, evaluator, events, rows, t, identity, wall_before + time.perf_counter() - wall_start)
            if on_step is not None:
                on_step(t, step_events)
    progress.close()

    metrics = _metrics(cfg, dataset, method_name, parts, strategy.name, session, evaluator, events, rows, n)
    if get(cfg, "save_meshes", True):
        session.mesh().export(out / "mesh_final.ply")
        if evaluator is not None:
            evaluator.gt_mesh().export(out / "gt_final.ply")
    metrics["wall_s"] = wall_before + time.perf_counter() - wall_start
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    log.info(
        "%s: fscore %s chamfer %s, %d bundles, %d updates, %d checkpoints, %.1f s",
        label,
        _fmt(metrics["fscore"]),
        _fmt(metrics["chamfer"]),
        metrics["n_bundles_new"],
        metrics["n_bundles_update"],
        metrics["n_checkpoints"],
        metrics["wall_s"],
    )
    return metrics


def _warm_up(parts: Any, dataset: Any, estimates: dict[int, dict[int, np.ndarray]], n: int) -> None:
    """Integrate (and de-integrate) one frame into a throwaway reconstruction, untimed.

    One-time costs (JIT compilation, lazy buffers, the first torch call) would otherwise
    land in the latency of whichever event comes first and bias the per-strategy means.
    The method's integrator is shared by every reconstruction (MethodParts), so this
    leaves the real one untouched.
    """
    from livepose.core.interfaces import Bundle, pose_is_valid

    for t in range(n):
        pose = estimates.get(t, {}).get(t)
        if pose is not None and pose_is_valid(pose):
            break
    else:
        return
    bundle = Bundle(-1, [dataset[t]], np.asarray(pose, dtype=np.float64)[None])
    scratch = parts.new_reconstruction()
    parts.integrator.integrate(scratch, bundle)
    if parts.deintegrator is not None:
        parts.deintegrator.deintegrate(scratch, bundle)


def _fmt(v: Any) -> str:
    return "-" if v is None else f"{v:.4f}"


def _write_csv(path: Path, fields: list[str], rows: list[dict[str, Any]]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        for r in rows:
            writer.writerow({k: ("" if v is None or (isinstance(v, float) and not math.isfinite(v)) else v) for k, v in r.items()})
    os.replace(tmp, path)


def _save_run_checkpoint(path: Path, session: OnlineSession, evaluator: Any, events: list, rows: list, t: int, identity: dict, wall_s: float) -> None:
    """Session + evaluator + what was written so far, in one file (written atomically)."""
    import torch

    state = {
        "format": _RESUME_FORMAT,
        "identity": identity,
        "t": t,
        "session": session.state_dict(),
        "evaluator": None if evaluator is None else evaluator.state_dict(),
        "events": list(events),
        "rows": [dict(r) for r in rows],
        "wall_s": wall_s,
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def _metrics(cfg, dataset, method_name, parts, strategy_name, session, evaluator, events, rows, n) -> dict[str, Any]:
    news = [e["latency_ms"] for e in events if e["kind"] == "new"]
    updates = [e["latency_ms"] for e in events if e["kind"] == "update"]
    summary = evaluator.summary() if evaluator is not None else {}
    out: dict[str, Any] = {
        "method": method_name,
        "integration": parts.info.get("integration"),
        "strategy": strategy_name,
        "dataset": get(cfg, "dataset.name"),
        "scene": getattr(dataset, "scene", ""),
        "posestream": get(cfg, "posestream.name"),
        "align_gravity": _is_aligned(dataset),
        "method_config": to_plain(get(cfg, "method")),  # tells variants of one method apart in `livepose report`
    }
    for k in METRIC_KEYS:
        out[k] = summary.get(k)
    out["method_stats"] = dict(parts.stats()) if parts.stats is not None else {}
    scored = [r for r in rows if r.get("fscore") is not None]
    for k in METRIC_KEYS:  # the last checkpoint's scores: the end state of the run
        out[f"final_{k}"] = scored[-1][k] if scored else None
    out.update(
        latency_new_ms=_mean(news),
        latency_update_ms=_mean(updates),
        n_frames=n,
        n_keyframes=session.n_keyframes,
        n_bundles_new=len(news),
        n_bundles_update=len(updates),
        n_skipped=sum(e["kind"] == "skipped" for e in events),
        n_checkpoints=len(rows),
        wall_s=None,
        recon_s=session.method_seconds_total,
        eval_s=float(evaluator.elapsed_s) if evaluator is not None else 0.0,
        memory_bytes=int(session.reconstruction.memory_bytes()),
        filter=to_plain(get(cfg, "filter")),
    )
    return out
