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

:func:`run_online` is three parts: :func:`run_settings` checks the top-level keys,
:func:`_setup` opens the dataset, stream, method, session and evaluator and computes the
config fingerprint, :class:`RunFolder` decides what the output folder allows (a fresh
run, a resume, a skip of a finished identical run, a refusal, or an overwrite staged in a
temporary folder) and :class:`_RunLog` keeps the growing files; the loop itself is short.
Callbacks (:mod:`livepose.core.callbacks`) see every step. docs/scheduler.md describes
the folder rules, the checkpoint format and the fingerprint.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Literal, Optional, Sequence, Union

import numpy as np

from livepose.core import plugins
from livepose.core.atomic import ensure_dir, output_error, replacing, write_text
from livepose.core.callbacks import BundleChange, RunCallback, RunContext, StepFunction
from livepose.core.config import get, to_plain
from livepose.core.errors import ConfigError, DataFormatError, LiveposeError, OutputError
from livepose.core.scheduler import Event, LazyFrame, OnlineSession, make_strategy
from livepose.core.method_config import build_method
from livepose.core.validation import check_keys, node_from_config, setting
from livepose.core.viewer import make_viewer, viewer_config
from livepose.core.viewer.meshes import MESH_SEQUENCE_DIR, CheckpointMeshes

__all__ = ["run_online", "run_settings", "RunSettings", "RunFolder", "CHECKPOINT_FILE", "METRICS_FILE", "METRIC_KEYS",
           "RESULT_FILES", "STAGING_DIR"]

log = logging.getLogger("livepose.run")

CHECKPOINT_FILE = "session.ckpt"
METRICS_FILE = "metrics.json"
EVENTS_FILE = "events.jsonl"
CHECKPOINTS_FILE = "checkpoints.csv"
MESH_FILES = ("mesh_final.ply", "gt_final.ply")
#: every file a run writes into its folder (metrics.json last: it marks a finished run)
RESULT_FILES = (EVENTS_FILE, CHECKPOINTS_FILE, CHECKPOINT_FILE, *MESH_FILES, METRICS_FILE)
#: where ``overwrite=true`` builds the new result before it replaces the old one
STAGING_DIR = ".livepose-staging"
#: hydra writes .hydra/{config,hydra,overrides}.yaml before every attempt, refused ones too; the
#: copy of the attempt that wrote the folder's run is kept here and put back after a refusal or skip
HYDRA_COPY = Path(".hydra") / "livepose-run"
_HYDRA_FILES = ("config.yaml", "hydra.yaml", "overrides.yaml")
METRIC_KEYS = ("acc", "comp", "chamfer", "prec", "recall", "fscore")
CONFIG_GROUPS = ("dataset", "posestream", "method", "strategy", "filter", "eval", "viewer")
_RESUME_FORMAT = "livepose-run-2"
_CSV_HEAD = ["t", "kinds", "n_new", "n_update", "latency_ms"]


# ----------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class RunSettings:
    """The top-level keys of the ``run`` config (configs/run.yaml)."""

    seed: int = setting(0, "seeds numpy and torch (and, by default, the simulated pose stream)")
    max_frames: Optional[int] = setting(None, "stop after this many frames; null = the whole sequence", ge=1)
    device: str = setting("cpu", "cpu | cuda | cuda:N: where a method that can (MethodSpec.devices) runs its networks; "
                                 "the TSDF engine and the evaluation stay on the CPU")
    save_meshes: Union[bool, Literal["checkpoints"]] = setting(
        True, "true: mesh_final.ply and gt_final.ply | checkpoints: also a numbered pair per checkpoint "
        "(checkpoint_meshes/) | false")
    resume: Optional[str] = setting(None, "a session checkpoint, or the run folder holding one, to continue from")
    checkpoint_every: int = setting(0, "save a session checkpoint every N time steps (0 = never)", ge=0)
    align_gravity: Union[bool, Literal["auto"]] = setting("auto", "rotate the scene so its up is +z: true | false | auto")
    warmup: bool = setting(True, "integrate one frame into a throwaway scene first (JIT costs stay out of latencies)")
    overwrite: bool = setting(False, "replace a run already in the output folder (atomically, when the new one is done)")
    threads: Optional[int] = setting(None, "CPU threads of this run (torch, numba, TSDF, OpenMP); null = leave as is", ge=1)


def run_settings(cfg: Any) -> RunSettings:
    """The typed top-level keys of a composed run config.

    Unknown top-level keys (``+max_frame=5``) are an error listing the valid ones, and
    every value is checked (``seed=abc``, ``checkpoint_every=-1``, ``max_frames=0``).
    """
    from livepose.core.validation import plain_node

    plain = plain_node(cfg)
    plain.pop("hydra", None)
    known = [f for f in RunSettings.__dataclass_fields__]
    check_keys(plain, [*known, *CONFIG_GROUPS], "run config (top-level keys)")
    return node_from_config(RunSettings, {k: v for k, v in plain.items() if k in known}, "", ignore=())


def _check_device(settings: RunSettings, cfg: Any) -> None:
    """The run's ``device`` exists here and the method computes there (``MethodSpec.devices``).

    WHY: a method that computes on the CPU would silently ignore ``device=cuda``; the TSDF
    engine and the evaluation always run on the CPU (docs/performance.md).
    """
    from livepose.core.device import resolve_device

    device = resolve_device(settings.device)
    if device.type == "cpu":
        return
    name = str(get(cfg, "method.name"))
    spec = plugins.get_method(name)
    if device.type not in spec.devices:
        raise ConfigError(
            f"device={settings.device}: method {name} computes on {' and '.join(spec.devices)} only "
            f"(MethodSpec.devices), so the setting would be ignored; use device=cpu"
        )


# ----------------------------------------------------------------------------- the run folder


class RunFolder:
    """The output folder of a run and the rules for writing into it.

    A folder is *fresh* when it holds nothing but hydra's ``.hydra/`` and log files,
    *finished* when it holds metrics.json, *unfinished* when it holds other run files
    (events.jsonl, checkpoints.csv, session.ckpt: a killed run), *foreign* otherwise.
    A fresh folder is written in place; a finished one whose fingerprint equals this
    run's is skipped; anything else is refused unless ``overwrite=true`` (a finished or
    foreign one), or ``resume=`` names the unfinished run's own checkpoint. An
    overwrite writes into :data:`STAGING_DIR` and moves the files into place at the
    end, so the old result stays whole until the new one is complete.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.staged = False

    @property
    def work_dir(self) -> Path:
        """Where this run writes (the folder itself, or its staging folder when overwriting)."""
        return self.path / STAGING_DIR if self.staged else self.path

    def state(self) -> str:
        """fresh | finished | unfinished | foreign."""
        if not self.path.exists():
            return "fresh"
        if not self.path.is_dir():
            raise OutputError(f"{self.path}: expected a folder for the run's output, but a file is in the way")
        names = set()
        try:
            for entry in self.path.iterdir():
                if entry.name in (".hydra", STAGING_DIR) or (entry.is_file() and entry.suffix == ".log"):
                    continue
                if entry.name.startswith(".") and ".tmp" in entry.name:
                    continue  # a temporary file of an interrupted atomic write
                names.add(entry.name)
        except OSError as exc:
            raise output_error(self.path, exc, "list the output folder") from None
        if METRICS_FILE in names:
            return "finished"
        if names & set(RESULT_FILES):
            return "unfinished"
        return "foreign" if names else "fresh"

    def precheck(self, settings: RunSettings, resume_path: Optional[Path]) -> str:
        """Refuse, before any data is read, what no fingerprint can allow; return the state."""
        state = self.state()
        own_checkpoint = resume_path is not None and resume_path.parent.resolve() == self.path.resolve()
        if state == "unfinished" and not (settings.overwrite or own_checkpoint):
            self.restore_hydra()
            raise ConfigError(
                f"{self.path}: holds an unfinished run (run files but no metrics.json). Continue it with "
                f"resume={self.path} (it needs a {CHECKPOINT_FILE}: checkpoint_every > 0), replace it with "
                "overwrite=true, or choose another folder"
            )
        if state == "foreign" and not settings.overwrite:
            raise ConfigError(
                f"{self.path}: the output folder is not empty and holds no livepose run; choose another folder "
                "(hydra.run.dir=...) or add overwrite=true (livepose's files are written beside the others)"
            )
        return state

    def finished_metrics(self) -> Optional[dict[str, Any]]:
        """The finished run's metrics.json (None when it cannot be read as one)."""
        try:
            data = json.loads((self.path / METRICS_FILE).read_text())
        except (OSError, ValueError):
            return None
        return data if isinstance(data, dict) else None

    def begin(self, state: str, settings: RunSettings) -> Path:
        """Prepare the folder to write into; returns :attr:`work_dir`."""
        ensure_dir(self.path)
        staging = self.path / STAGING_DIR
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)  # a crashed overwrite's partial result
        self.staged = settings.overwrite and state != "fresh"
        work = ensure_dir(self.work_dir)
        self._copy_hydra(self.path / ".hydra", (staging / ".hydra") if self.staged else (self.path / HYDRA_COPY))
        return work

    @staticmethod
    def _copy_hydra(src: Path, dst: Path) -> None:
        files = [src / name for name in _HYDRA_FILES if (src / name).is_file()]
        if not files:
            return
        try:
            dst.mkdir(parents=True, exist_ok=True)
            for f in files:
                shutil.copy2(f, dst / f.name)
        except OSError as exc:
            raise output_error(dst, exc, "keep a copy of hydra's config files") from None

    def restore_hydra(self) -> None:
        """Put back the .hydra files of the run this folder holds (hydra rewrote them for the refused attempt)."""
        copy = self.path / HYDRA_COPY
        if copy.is_dir():
            self._copy_hydra(copy, self.path / ".hydra")

    def commit(self) -> None:
        """Move a staged result into place: old metrics.json first, the new one last."""
        if not self.staged:
            return
        src = self.path / STAGING_DIR
        produced = {p.name for p in src.iterdir()}
        try:
            (self.path / METRICS_FILE).unlink(missing_ok=True)  # from here on the folder is not "finished"
            for name in RESULT_FILES:
                if name in produced:
                    os.replace(src / name, self.path / name)
                elif name != METRICS_FILE:
                    (self.path / name).unlink(missing_ok=True)  # the old run's, not written by this one
            _replace_folder(src / MESH_SEQUENCE_DIR, self.path / MESH_SEQUENCE_DIR)
            if (src / ".hydra").is_dir():
                shutil.rmtree(self.path / HYDRA_COPY, ignore_errors=True)
                self._copy_hydra(src / ".hydra", self.path / HYDRA_COPY)
        except OSError as exc:
            raise output_error(self.path, exc, "move the new result into place") from None
        shutil.rmtree(src, ignore_errors=True)
        self.staged = False


def _resume_path(value: Any) -> Path:
    path = Path(str(value))
    if path.is_dir():
        path = path / CHECKPOINT_FILE
    if not path.is_file():
        raise DataFormatError(f"resume={value}: no session checkpoint there (expected a file or a run directory with {CHECKPOINT_FILE})")
    return path


def _replace_folder(new: Path, old: Path) -> None:
    """The staged run's folder replaces the old run's (which goes when the new run wrote none)."""
    if old.is_dir():
        shutil.rmtree(old)
    if new.is_dir():
        os.replace(new, old)


# ----------------------------------------------------------------------------- setup


def _estimates_by_step(stream: Any, n: int) -> dict[int, dict[int, np.ndarray]]:
    """{t: {frame: 4x4 camera-to-world}} for t < n and frames < n (later ones are cut off).

    An online stream (a SLAM in the loop) gives a lazy view instead: looking up step t
    computes it then (docs/slam.md).
    """
    from livepose.core.posestream.online import OnlineEstimates, OnlinePoseStream

    if isinstance(stream, OnlinePoseStream):
        return OnlineEstimates(stream, n)  # type: ignore[return-value]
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
    from livepose.core.posestream.online import OnlinePoseStream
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
    if isinstance(stream, OnlinePoseStream):  # stays online: each step's estimates are rotated as they come
        return GravityAligned(dataset, T), stream.transformed(T, align_gravity=T.tolist())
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
    from livepose.core.evaluation import OnlineEvaluator, eval_config

    c = eval_config(get(cfg, "eval"))
    if not c.enabled:
        return None
    return OnlineEvaluator(c, dataset)


def _plugin_step(what: str, name: str, call: Callable[[], Any]) -> Any:
    """Run a plugin's open/make/build; a plain ValueError/TypeError from it names the config group."""
    try:
        return call()
    except LiveposeError:
        raise
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{what}={name}: {exc}") from None


@dataclass
class _Setup:
    """Everything :func:`run_online` opened, and the config fingerprint."""

    dataset: Any
    stream: Any
    method_name: str
    parts: Any
    strategy: Any
    session: OnlineSession
    n: int
    estimates: dict[int, dict[int, np.ndarray]]
    inputs: dict[str, Any]
    fingerprint: str


def _setup(cfg: Any, settings: RunSettings) -> _Setup:
    """Open the dataset, the pose stream and the method; compute the fingerprint."""
    from livepose.core.provenance import fingerprint, run_inputs

    for group in ("dataset", "posestream", "method", "strategy"):
        if not get(cfg, f"{group}.name"):
            raise ConfigError(f"{group}.name is missing: pick one with {group}=<name>")
    from livepose.core.datasets import open_dataset

    dataset_name = str(get(cfg, "dataset.name"))
    # open_dataset: the dataset.poses override and the pose-convention checks (docs/data.md)
    dataset = _plugin_step("dataset", dataset_name, lambda: open_dataset(get(cfg, "dataset")))
    method_name = str(get(cfg, "method.name"))
    method_spec = plugins.get_method(method_name)
    if method_spec.needs_depth and not dataset.has_depth:
        raise ConfigError(f"method={method_name} needs sensor depth, but dataset {dataset.describe()} has none")
    stream_name = str(get(cfg, "posestream.name"))
    stream = _plugin_step("posestream", stream_name,
                          lambda: plugins.get_posestream(stream_name).make(get(cfg, "posestream"), dataset))
    raw_dataset = dataset
    dataset, stream = _align_gravity(settings.align_gravity, method_spec, dataset, stream)
    strategy = make_strategy(get(cfg, "strategy"))
    # typed config (MethodSpec.config) or the yaml's keys checked; parts checked against the interfaces
    parts = _plugin_step("method", method_name, lambda: build_method(method_spec, get(cfg, "method")))
    session = _plugin_step("method", method_name, lambda: OnlineSession(parts, strategy, get(cfg, "filter")))
    n = len(dataset) if settings.max_frames is None else min(len(dataset), settings.max_frames)
    inputs = run_inputs(to_plain(cfg), dataset=raw_dataset, stream_file=stream.meta.get("file"),
                        weights=parts.info.get("weights"), n_frames=n)
    return _Setup(dataset, stream, method_name, parts, strategy, session, n, _estimates_by_step(stream, n),
                  inputs, fingerprint(inputs))


def _check_nodes(cfg: Any) -> None:
    """The filter, eval and viewer nodes, checked before any data is read (``eval.workers=0``, a misspelt key)."""
    from livepose.core.evaluation import eval_config
    from livepose.core.scheduler.filter import FilterConfig

    FilterConfig.from_cfg(get(cfg, "filter"))
    eval_config(get(cfg, "eval"))
    viewer_config(get(cfg, "viewer"))


def _seed_everything(seed: int) -> None:
    np.random.seed(seed % (2**32))
    import torch

    torch.manual_seed(seed)


# ----------------------------------------------------------------------------- the growing files


class _RunLog:
    """events.jsonl (appended as events happen), checkpoints.csv (rewritten atomically per
    checkpoint) and the session checkpoint, in the folder the run writes to."""

    def __init__(self, folder: Path, events: list[dict[str, Any]], rows: list[dict[str, Any]]) -> None:
        self.folder = folder
        self.events = events
        self.rows = rows
        self.events_path = folder / EVENTS_FILE
        self.csv_path = folder / CHECKPOINTS_FILE
        self.csv_fields = list(_CSV_HEAD)
        if rows:
            self.csv_fields += [k for k in rows[0] if k not in self.csv_fields]
        with replacing(self.events_path) as tmp:  # a resume starts from the checkpoint's events
            with open(tmp, "w") as fh:
                for e in events:
                    fh.write(json.dumps(e) + "\n")
        self._write_csv()
        try:
            self._events_fh = self.events_path.open("a")
        except OSError as exc:
            raise output_error(self.events_path, exc) from None

    def add_events(self, step_events: list[Event]) -> None:
        try:
            for e in step_events:
                d = e.to_dict()
                self.events.append(d)
                self._events_fh.write(json.dumps(d) + "\n")
            self._events_fh.flush()
        except OSError as exc:
            raise output_error(self.events_path, exc) from None

    def add_row(self, row: dict[str, Any]) -> None:
        self.csv_fields += [k for k in row if k not in self.csv_fields]
        self.rows.append(row)
        self._write_csv()

    def _write_csv(self) -> None:
        with replacing(self.csv_path) as tmp:
            with tmp.open("w", newline="") as fh:
                writer = csv.DictWriter(fh, fieldnames=self.csv_fields, extrasaction="ignore")
                writer.writeheader()
                for r in self.rows:
                    writer.writerow({k: ("" if v is None or (isinstance(v, float) and not math.isfinite(v)) else v)
                                     for k, v in r.items()})

    def close(self) -> None:
        try:
            self._events_fh.close()
        except OSError as exc:
            raise output_error(self.events_path, exc) from None


def _save_run_checkpoint(path: Path, session: OnlineSession, evaluator: Any, events: list, rows: list, t: int,
                         inputs: dict, fp: str, wall_s: float) -> None:
    """Session + evaluator + what was written so far, in one state file (written atomically)."""
    from livepose.core.statefile import write_state

    state = {
        "format": _RESUME_FORMAT,
        "fingerprint": fp,
        "inputs": inputs,
        "t": t,
        "session": session.state_dict(),
        "evaluator": None if evaluator is None else evaluator.state_dict(),
        "events": list(events),
        "rows": [dict(r) for r in rows],
        "wall_s": wall_s,
    }
    write_state(path, state, kind="run")


def _read_run_checkpoint(path: Path) -> dict[str, Any]:
    """The run checkpoint at ``path``, its structure checked (read before any data is opened)."""
    from livepose.core.statefile import read_state

    saved = read_state(path, kind="run", what="run checkpoint")
    if not isinstance(saved, dict) or saved.get("format") != _RESUME_FORMAT:
        raise DataFormatError(f"{path}: not a livepose run checkpoint (expected format {_RESUME_FORMAT!r})")
    missing = [k for k in ("inputs", "t", "session", "evaluator", "events", "rows", "wall_s") if k not in saved]
    if missing:
        raise DataFormatError(f"{path}: the run checkpoint lacks {missing}")
    if not isinstance(saved["inputs"], dict):
        raise DataFormatError(f"{path}: the run checkpoint's 'inputs' must be a mapping")
    return saved


def _check_resume_inputs(saved: dict[str, Any], setup: _Setup, resume: Any) -> None:
    """The checkpoint must come from a run of this configuration (every differing key listed)."""
    from livepose.core.provenance import describe_differences, differing_keys

    diff = differing_keys(saved["inputs"], setup.inputs)
    if diff:
        raise ConfigError(
            f"resume={resume}: the checkpoint was written by a run with other settings for {diff}: "
            + describe_differences(saved["inputs"], setup.inputs)
        )


def _load_run_checkpoint(saved: dict[str, Any], path: Path, setup: _Setup, evaluator: Any) -> tuple[list, list, int, float]:
    """Restore session and evaluator from a read checkpoint; (events, rows, next t, wall seconds so far)."""
    setup.session.load_state_dict(saved["session"], source=str(path))
    if evaluator is not None:
        if not isinstance(saved["evaluator"], dict):
            raise DataFormatError(f"{path}: the run checkpoint holds no evaluator state, but eval.enabled is true")
        try:
            evaluator.load_state_dict(saved["evaluator"])
        except LiveposeError:
            raise
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise DataFormatError(f"{path}: malformed evaluator state ({type(exc).__name__}: {exc})") from None
    try:
        events = [dict(e) for e in saved["events"]]
        rows = [dict(r) for r in saved["rows"]]
        return events, rows, int(saved["t"]) + 1, float(saved["wall_s"])
    except (TypeError, ValueError) as exc:
        raise DataFormatError(f"{path}: malformed run checkpoint ({exc})") from None


# ----------------------------------------------------------------------------- the run


def run_online(
    cfg: Any,
    out_dir: str | os.PathLike,
    on_step: Optional[Callable[[int, list[Event]], None]] = None,
    callbacks: Sequence[RunCallback] = (),
) -> dict[str, Any]:
    """Run one online reconstruction + evaluation; write the run directory; return metrics.json's dict.

    Args:
        cfg: the composed ``run`` config (dataset, posestream, method, strategy, filter, eval,
            max_frames, resume, checkpoint_every, save_meshes, seed, overwrite, ...).
        out_dir: the run directory (see :class:`RunFolder` for what it may already hold).
        on_step: called as ``on_step(t, events)`` after every time step (kept for scripts;
            tests raise from it to kill a run mid-way).
        callbacks: :class:`~livepose.core.callbacks.RunCallback` objects (docs/architecture.md).
    Returns:
        metrics.json's content; when the folder already held this configuration's finished
        result, that result (with ``skipped: True``; nothing is recomputed or written).
    Raises:
        ConfigError / DataFormatError / OutputError naming what is wrong. A run whose every
        checkpoint is unscored (no ground truth to score against) writes its files and then
        raises DataFormatError saying why.
    """
    wall_start = time.perf_counter()
    settings = run_settings(cfg)
    _check_device(settings, cfg)
    from livepose.core.threads import apply_threads

    apply_threads(settings.threads)
    folder = RunFolder(out_dir)
    resume_path = _resume_path(settings.resume) if settings.resume else None  # fail before any data is read
    _check_nodes(cfg)
    state = folder.precheck(settings, resume_path)
    # viewer=none: no viewer (rerun is not imported); then the plugins' own (the run_callbacks hook)
    watchers = [*make_viewer(get(cfg, "viewer")), *plugins.plugin_run_callbacks(cfg)]
    saved = _read_run_checkpoint(resume_path) if resume_path is not None else None
    _seed_everything(settings.seed)
    setup = _setup(cfg, settings)
    if state == "finished" and not settings.overwrite:
        return _skip_or_refuse(folder, setup)
    if saved is not None:
        try:
            _check_resume_inputs(saved, setup, settings.resume)
        except ConfigError:
            folder.restore_hydra()
            raise
    work = folder.begin(state, settings)

    if settings.warmup:
        _warm_up(setup.parts, setup.dataset, setup.estimates, setup.n)
    evaluator = _make_evaluator(cfg, setup.dataset)
    events: list[dict[str, Any]] = []
    rows: list[dict[str, Any]] = []
    start_t, wall_before = 0, 0.0
    if resume_path is not None:
        events, rows, start_t, wall_before = _load_run_checkpoint(saved, resume_path, setup, evaluator)
        log.info("resumed %s at time step %d", resume_path, start_t)
    runlog = _RunLog(work, events, rows)
    ctx = RunContext(cfg=cfg, out_dir=folder.path, dataset=setup.dataset, session=setup.session, evaluator=evaluator,
                     method=setup.method_name, strategy=setup.strategy.name, n_frames=setup.n, start_t=start_t,
                     fingerprint=setup.fingerprint, rows=runlog.rows)
    outputs = [CheckpointMeshes(work / MESH_SEQUENCE_DIR)] if settings.save_meshes == "checkpoints" else []
    hooks = [*callbacks, *outputs, *watchers, *([StepFunction(on_step)] if on_step is not None else [])]
    track_changes = any(not isinstance(h, StepFunction) for h in hooks)  # BundleChange poses cost a little per step
    for hook in hooks:
        _call(hook, "on_run_start", ctx)

    label = f"{setup.method_name}/{setup.strategy.name}"
    log.info("%s on %s: %d frames, stream %s", label, setup.dataset.describe(), setup.n, get(cfg, "posestream.name"))
    from tqdm import tqdm

    progress = tqdm(range(start_t, setup.n), total=setup.n, initial=start_t, desc=label, unit="frame", mininterval=1.0,
                    dynamic_ncols=True)
    try:
        for t in progress:
            step_events = _step(setup, t, ctx, track_changes)
            runlog.add_events(step_events)
            row = _checkpoint_row(t, step_events, setup.session, evaluator)
            if row is not None:
                runlog.add_row(row)
                if row.get("fscore") is not None:
                    progress.set_postfix(fscore=f"{row['fscore']:.3f}", refresh=False)
                for hook in hooks:
                    _call(hook, "on_checkpoint", ctx, t, row)
            if settings.checkpoint_every > 0 and (t + 1) % settings.checkpoint_every == 0 and t + 1 < setup.n:
                _save_run_checkpoint(work / CHECKPOINT_FILE, setup.session, evaluator, runlog.events, runlog.rows, t,
                                     setup.inputs, setup.fingerprint, wall_before + time.perf_counter() - wall_start)
            for hook in hooks:
                _call(hook, "on_step", ctx, t, step_events)
    finally:
        progress.close()
        runlog.close()

    metrics = _metrics(cfg, settings, setup, evaluator, runlog.events, runlog.rows)
    if settings.save_meshes:
        _export_mesh(setup.session.mesh(), work / MESH_FILES[0])
        if evaluator is not None:
            _export_mesh(evaluator.gt_mesh(), work / MESH_FILES[1])
    metrics["wall_s"] = wall_before + time.perf_counter() - wall_start
    write_text(work / METRICS_FILE, json.dumps(metrics, indent=2) + "\n")
    folder.commit()
    log.info(
        "%s: fscore %s chamfer %s, %d bundles, %d updates, %d checkpoints (%d unscored), %.1f s",
        label, _fmt(metrics["fscore"]), _fmt(metrics["chamfer"]), metrics["n_bundles_new"], metrics["n_bundles_update"],
        metrics["n_checkpoints"], metrics["n_unscored_checkpoints"], metrics["wall_s"],
    )
    for hook in hooks:
        _call(hook, "on_run_end", ctx, metrics)
    _raise_if_unscored(metrics, folder.path)
    return metrics


def _call(hook: Any, name: str, *args: Any) -> None:
    method = getattr(hook, name, None)
    if method is not None:
        method(*args)


def _read_frame(dataset: Any, evaluator: Any, t: int) -> Any:
    """Frame t from the dataset (a keyframe the session asks for); its depth is offered to the live GT."""
    frame = dataset[t]
    if evaluator is not None:
        evaluator.offer_frame(frame, t)  # keyed by t: the index the live GT reads, whatever frame.index says
    return frame


def _step(setup: _Setup, t: int, ctx: RunContext, track_changes: bool) -> list[Event]:
    """Feed frame t and the estimates issued at t; step the session; record the poses each event moved."""
    session = setup.session
    issued = dict(setup.estimates.get(t, {}))
    before = {bid: rec.integrated_poses() for bid, rec in session.bundles.items()} if track_changes else {}
    session.add_frame(LazyFrame(t, lambda t=t: _read_frame(setup.dataset, ctx.evaluator, t)), issued.pop(t, None))
    session.update_poses(issued)
    step_events = session.step()
    ctx.changes = [_change(e, before.get(e.bundle_id), session) for e in step_events] if track_changes else []
    return step_events


def _change(event: Event, stale: Optional[dict[int, np.ndarray]], session: OnlineSession) -> BundleChange:
    record = session.bundles[event.bundle_id]
    if event.kind == "skipped":
        current = session.current_poses()
        now = {v: current[v] for v in record.views if v < len(current) and np.isfinite(current[v]).all()}
    else:
        now = record.integrated_poses()
    views = sorted(set(now) | set(stale or {}))

    def stack(poses: Optional[dict[int, np.ndarray]]) -> Optional[np.ndarray]:
        if poses is None:
            return None
        return np.stack([poses.get(v, np.full((4, 4), np.nan)) for v in views]) if views else np.zeros((0, 4, 4))

    return BundleChange(event, views, stack(stale) if event.kind != "new" else None, stack(now))


def _checkpoint_row(t: int, step_events: list[Event], session: OnlineSession, evaluator: Any) -> Optional[dict[str, Any]]:
    """The checkpoints.csv row of step t (scored when there is an evaluator), None when t is no checkpoint."""
    issued_events = [e for e in step_events if e.issued]
    if not issued_events:
        return None
    row: dict[str, Any] = {
        "t": t,
        "kinds": ";".join(sorted({e.kind for e in issued_events})),
        "n_new": sum(e.kind == "new" for e in issued_events),
        "n_update": sum(e.kind == "update" for e in issued_events),
        "latency_ms": sum(e.latency_ms for e in issued_events),
    }
    if evaluator is not None:
        n_unscored = evaluator.n_unscored
        scored = evaluator.checkpoint(t, session.mesh(), session.current_poses(t + 1))
        row.update(scored or {})
        if evaluator.n_unscored == 1 and n_unscored == 0:
            log.warning("checkpoint t=%d is not scored: %s (later unscored checkpoints are counted in metrics.json)",
                        t, row.get("unscored"))
    return row


def _export_mesh(mesh: Any, path: Path) -> None:
    with replacing(path) as tmp:
        mesh.export(tmp)


def _skip_or_refuse(folder: RunFolder, setup: _Setup) -> dict[str, Any]:
    """A finished run in the folder: skip when it is this configuration's, else refuse."""
    from livepose.core.provenance import describe_differences, differing_keys

    folder.restore_hydra()  # whatever happens below, the folder's .hydra describes the run it holds
    old = folder.finished_metrics()
    if old is None:
        raise ConfigError(f"{folder.path / METRICS_FILE}: the folder holds a run whose metrics.json cannot be read; "
                          "add overwrite=true to replace it, or choose another folder")
    saved = old.get("fingerprint_inputs")
    if isinstance(saved, dict):  # keys recorded by an older livepose that no longer shape results do not count
        from livepose.core.provenance import without_non_result_keys

        saved = without_non_result_keys(saved)
    same = old.get("fingerprint") == setup.fingerprint or (isinstance(saved, dict) and not differing_keys(saved, setup.inputs))
    if same:  # equal values written differently (3 and 3.0, after a config became typed) are the same settings
        log.info("%s: skipped: the folder already holds the finished result of this configuration (fingerprint %s); "
                 "add overwrite=true to compute it again", folder.path, setup.fingerprint[:19])
        _raise_if_unscored(old, folder.path)
        return {**old, "skipped": True}
    if isinstance(saved, dict):
        why = f"other settings for {differing_keys(saved, setup.inputs)}: {describe_differences(saved, setup.inputs)}"
    else:
        why = "a run of an older livepose (its metrics.json has no config fingerprint)"
    raise ConfigError(f"{folder.path}: holds the finished result of {why}. Add overwrite=true to replace it "
                      "(atomically, once the new run is done), or choose another folder")


def _raise_if_unscored(metrics: dict[str, Any], out: Path) -> None:
    """A run with checkpoints but no scored one (or none at all) is an error: there was nothing to score against."""
    if not metrics.get("eval_enabled", True):
        return
    n = int(metrics.get("n_checkpoints") or 0)
    if n and int(metrics.get("n_unscored_checkpoints") or 0) < n:
        return
    if n:
        why = f"all {n} checkpoints are unscored: {metrics.get('unscored_reason') or 'the live ground truth was empty'}"
    else:
        why = (f"no checkpoint in {metrics.get('n_frames')} frames: no bundle was integrated ({metrics.get('n_keyframes')} "
               "keyframes; every pose lost or rejected, or too few keyframes for one bundle)")
    raise DataFormatError(f"{out}: nothing was scored: {why}. The run's files are written (metrics are null)")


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
        if getattr(estimates, "online", False):
            return  # never compute an online stream ahead of the frames
    else:
        return
    bundle = Bundle(-1, [dataset[t]], np.asarray(pose, dtype=np.float64)[None])
    scratch = parts.new_reconstruction()
    parts.integrator.integrate(scratch, bundle)
    if parts.deintegrator is not None:
        parts.deintegrator.deintegrate(scratch, bundle)


def _fmt(v: Any) -> str:
    return "-" if v is None else f"{v:.4f}"


def _metrics(cfg: Any, settings: RunSettings, setup: _Setup, evaluator: Any, events: list, rows: list) -> dict[str, Any]:
    from livepose.core.provenance import code_version

    news = [e["latency_ms"] for e in events if e["kind"] == "new"]
    updates = [e["latency_ms"] for e in events if e["kind"] == "update"]
    summary = evaluator.summary() if evaluator is not None else {}
    session, parts = setup.session, setup.parts
    out: dict[str, Any] = {
        "method": setup.method_name,
        "integration": parts.info.get("integration"),
        "strategy": setup.strategy.name,
        "dataset": get(cfg, "dataset.name"),
        "scene": getattr(setup.dataset, "scene", ""),
        "posestream": get(cfg, "posestream.name"),
        "align_gravity": _is_aligned(setup.dataset),
        "method_config": to_plain(get(cfg, "method")),  # tells variants of one method apart in `livepose report`
    }
    for k in METRIC_KEYS:
        out[k] = summary.get(k)
    out["method_stats"] = dict(parts.stats()) if parts.stats is not None else {}
    scored = [r for r in rows if r.get("fscore") is not None]
    for k in METRIC_KEYS:  # the last scored checkpoint's scores: the end state of the run
        out[f"final_{k}"] = scored[-1][k] if scored else None
    unscored = [r for r in rows if r.get("fscore") is None] if evaluator is not None else []
    out.update(
        latency_new_ms=_mean(news),
        latency_update_ms=_mean(updates),
        n_frames=setup.n,
        n_keyframes=session.n_keyframes,
        n_bundles_new=len(news),
        n_bundles_update=len(updates),
        n_skipped=sum(e["kind"] == "skipped" for e in events),
        n_checkpoints=len(rows),
        n_unscored_checkpoints=len(unscored),
        first_unscored_t=unscored[0]["t"] if unscored else None,
        unscored_reason=unscored[-1].get("unscored") if unscored else None,
        eval_enabled=evaluator is not None,
        eval_stride=evaluator.cfg.stride if evaluator is not None else None,  # 1 = paper Eq. 1 (every frame)
        wall_s=None,
        recon_s=session.method_seconds_total,
        eval_s=float(evaluator.elapsed_s) if evaluator is not None else 0.0,
        memory_bytes=int(session.reconstruction.memory_bytes()),
        filter=to_plain(get(cfg, "filter")),
        seed=settings.seed,
        fingerprint=setup.fingerprint,
        fingerprint_inputs=setup.inputs,
        table2_row=_table2_row(),
        **code_version(),
    )
    return out


def _table2_row() -> Optional[str]:
    """The paper's Table 2 row this run is (``+table2_row=e`` of ``experiment=table2``), for the report's letters."""
    try:
        from hydra.core.hydra_config import HydraConfig

        choice = HydraConfig.get().runtime.choices.get("table2_row")
    except Exception:  # noqa: BLE001 - not run through Hydra (a script, the bench): no row
        return None
    return str(choice) if choice else None
