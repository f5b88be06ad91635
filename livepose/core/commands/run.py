"""``livepose run [overrides]``: one online reconstruction + evaluation (``-m`` sweeps).

Each job writes its run directory (hydra's output dir) through
:func:`livepose.core.runner.run_online`, prints the one-row table and returns the
F-score, so hydra sweepers can optimise it.
"""

from __future__ import annotations

import logging
from typing import Any, Optional, Sequence

import livepose.core.config  # noqa: F401  (registers the ${livepose_scene:...} resolver, in launcher workers too)
from livepose.core.errors import LiveposeError, OutputError
from livepose.core.evaluation.rundir import FAILURE_FILE, RESOLVED, last_attempt_failed  # the error log a failed job leaves

log = logging.getLogger("livepose.run")

#: config groups whose option names are the registry names (checked before hydra runs)
_CHECKED_GROUPS = ("method", "strategy")


def check_group_names(argv: Sequence[str]) -> None:
    """Fail early, listing the installed names, on ``method=`` / ``strategy=`` names no plugin registered."""
    from livepose.core import plugins

    for arg in argv:
        if arg.startswith("-") or "=" not in arg:
            continue
        key, value = arg.split("=", 1)
        key = key.lstrip("+~")
        if key not in _CHECKED_GROUPS or "(" in value or "*" in value:
            continue
        for name in filter(None, (v.strip() for v in value.split(","))):
            plugins.get(key, name)  # UnknownNameError lists the installed ones


def run_task(cfg: Any, errors: list) -> Any:
    """The hydra task: run into the hydra output dir, print the table, return the F-score."""
    from hydra.core.hydra_config import HydraConfig

    from livepose.core.runner import run_online

    out_dir = HydraConfig.get().runtime.output_dir
    try:
        metrics = run_online(cfg, out_dir)
    except LiveposeError as exc:
        _record_failure(out_dir, exc)
        errors.append(exc)
        return None
    except OSError as exc:  # not through livepose's own writers (e.g. a plugin's file)
        error = OutputError(f"{exc.filename or out_dir}: {exc.strerror or exc}")
        _record_failure(out_dir, error)
        errors.append(error)
        return None
    except Exception as exc:  # a bug (a plugin's, or ours): recorded for the sweep's check, then raised as is
        _record_failure(out_dir, exc)
        raise
    _record_resolved(out_dir)
    from livepose.core.evaluation import format_table

    skipped = " (skipped: it already holds the finished result of this config fingerprint)" if metrics.get("skipped") else ""
    print(f"\n{out_dir}{skipped}\n{format_table([metrics])}\n", flush=True)
    return metrics.get("fscore")


def _record_failure(out_dir: str, exc: Exception) -> None:
    """Log the error and leave it in the job's folder: a sweep's other jobs go on, and a job run
    by a launcher in another process (joblib, SLURM) still says why it failed."""
    import time
    from pathlib import Path

    log.error("%s", exc)
    stamp = time.strftime('%Y-%m-%d %H:%M:%S')
    try:
        with (Path(out_dir) / FAILURE_FILE).open("a") as fh:
            fh.write(f"{stamp} {type(exc).__name__}: {exc}\n")
        return
    except OSError:
        pass  # the folder itself is what failed: say so in the sweep's own log, if this is a sweep
    sweep_dir = _sweep_dir()
    if sweep_dir is None:
        return  # a single run: the error reaches the command itself
    try:
        with (sweep_dir / SWEEP_FAILURE_FILE).open("a") as fh:
            fh.write(f"{out_dir}\t{stamp} {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}\n")
    except OSError:
        pass  # nor the sweep's folder: the log line above is the only record


#: in a sweep's folder: the failures of jobs whose own folder could not be written (job folder, tab, error)
SWEEP_FAILURE_FILE = "livepose-sweep-errors.log"


def _sweep_dir() -> Optional[Any]:
    """The sweep's folder when this job runs in a multirun, else None."""
    from pathlib import Path

    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        hc = HydraConfig.get()
        return Path(str(hc.sweep.dir)) if hc.mode == RunMode.MULTIRUN else None
    except Exception:  # noqa: BLE001 - no Hydra context: not a sweep
        return None


def _record_resolved(out_dir: str) -> None:
    """After an attempt that ended well (a finished run, or a skip of the finished one), close the
    folder's error log with a :data:`RESOLVED` line: its failures are then history, for
    ``livepose report`` and :class:`SweepFailures` (a skip rewrites nothing, so the log may be
    newer than metrics.json)."""
    import time
    from pathlib import Path

    path = Path(out_dir) / FAILURE_FILE
    try:
        if not path.is_file() or not last_attempt_failed(path):
            return
        with path.open("a") as fh:
            fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {RESOLVED} this attempt ended with the result in metrics.json\n")
    except OSError:
        pass  # the log stays as it was: report names the folder, the result is still in the table


class SweepFailures:
    """Hydra callback (configs/run.yaml ``hydra.callbacks``): after a sweep, the job folders that failed.

    Why: joblib and SLURM run each job in a process of its own, so a job's error never
    reaches the submitting command, whose exit status said "all went well" while runs
    were missing. The jobs leave :data:`FAILURE_FILE` in their folder (any launcher, any
    machine sharing the folder); after the sweep this scans ``hydra.sweep.dir`` for those
    appended to since the sweep started with a failure among the new lines (not only a
    :data:`RESOLVED` line), and ``livepose run`` exits with status 1 naming them.
    """

    #: job folders that failed in the sweeps of this process (read by :func:`main`)
    failed: list = []
    #: (callback, config) of a sweep whose end hook has not run yet: a job that crashed with a
    #: bug (not a livepose error) makes Hydra's basic sweeper raise after the batch, before it
    _open: Optional[tuple] = None

    def __init__(self, **_: Any) -> None:
        self._before: Optional[dict] = None
        self._sweep_log_before = 0

    @staticmethod
    def _logs(config: Any) -> dict:
        """FAILURE_FILE path -> (size, mtime ns) of every one under the sweep folder now."""
        from pathlib import Path

        sweep_dir = Path(str(config.hydra.sweep.dir))
        if not sweep_dir.is_dir():
            return {}
        out = {}
        for p in sweep_dir.rglob(FAILURE_FILE):
            try:
                st = p.stat()
            except OSError:  # gone since the listing
                continue
            out[p] = (st.st_size, st.st_mtime_ns)
        return out

    @staticmethod
    def _failed_since(path: Any, before: Optional[tuple]) -> bool:
        """Whether a line written to the error log ``path`` since ``before`` (its (size, mtime ns)
        at the sweep's start, None if it was not there) is a failure, not a :data:`RESOLVED` line
        (another job of the sweep in the same folder may have ended well after it)."""
        try:
            data = path.read_bytes()
        except OSError:
            return True  # changed during the sweep and unreadable: named rather than lost
        if before is not None and len(data) >= before[0]:
            data = data[before[0]:]  # appended since (the log is only ever appended to)
        for line in data.decode(errors="replace").splitlines():
            parts = line.strip().split(" ", 2)
            if line.strip() and not (len(parts) == 3 and parts[2].startswith(RESOLVED)):
                return True
        return False

    @staticmethod
    def _sweep_log_size(config: Any) -> int:
        from pathlib import Path

        try:
            return (Path(str(config.hydra.sweep.dir)) / SWEEP_FAILURE_FILE).stat().st_size
        except OSError:
            return 0

    def on_multirun_start(self, config: Any, **_: Any) -> None:
        self._before = self._logs(config)  # failures of earlier submissions are not this sweep's
        self._sweep_log_before = self._sweep_log_size(config)
        SweepFailures.failed = []
        SweepFailures._open = (self, config)

    def on_multirun_end(self, config: Any, **_: Any) -> None:
        from pathlib import Path

        if self._before is None:
            return
        now = self._logs(config)
        failed = {str(p.parent) for p, stamp in now.items()
                  if self._before.get(p) != stamp and self._failed_since(p, self._before.get(p))}
        # jobs whose own folder could not be written left their failure in the sweep's log
        try:
            data = (Path(str(config.hydra.sweep.dir)) / SWEEP_FAILURE_FILE).read_bytes()[self._sweep_log_before:]
        except OSError:
            data = b""
        failed.update(line.split("\t", 1)[0] for line in data.decode(errors="replace").splitlines() if "\t" in line)
        SweepFailures.failed = sorted(failed)
        SweepFailures._open = None

    @classmethod
    def close_after_crash(cls) -> list:
        """The failed job folders of a sweep that raised before its end hook ran (else [])."""
        opened, cls._open = cls._open, None
        if opened is None:
            return []
        callback, config = opened
        callback.on_multirun_end(config)
        return cls.failed

    # the job-side hooks hydra calls too (nothing to do there)
    def on_run_start(self, config: Any, **_: Any) -> None: ...
    def on_run_end(self, config: Any, **_: Any) -> None: ...
    def on_job_start(self, config: Any, **_: Any) -> None: ...
    def on_job_end(self, config: Any, job_return: Any, **_: Any) -> None: ...


def methods_help() -> str:
    """The installed methods (plugins included) with their config fields, for ``livepose run --help``."""
    from omegaconf import OmegaConf

    from livepose.core.method_keys import method_yaml
    from livepose.core.plugins import registry
    from livepose.core.validation import describe_fields

    lines = ["Installed methods (method=NAME; fields: method.FIELD=VALUE):"]
    for name, reg in sorted(registry("method").items()):
        spec = reg.spec
        lines.append(f"  {name} [{reg.plugin}]: {spec.description}")
        if spec.config is not None:
            fields = describe_fields(spec.config).splitlines()
        else:
            path = method_yaml(name)
            node = OmegaConf.to_container(OmegaConf.load(path), resolve=False) if path else {}
            fields = [f"{k} ({v!r})" if not isinstance(v, dict) else f"{k} (a node)"
                      for k, v in (node or {}).items() if k not in ("name", "defaults")]
        lines += [f"      {f}" for f in fields]
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    from livepose.core.config import hydra_app

    if any(a in ("-h", "--help") for a in argv):
        print(methods_help() + "\n", flush=True)
    check_group_names(argv)
    errors: list = []
    SweepFailures.failed, SweepFailures._open = [], None
    try:
        hydra_app("run", lambda cfg: run_task(cfg, errors), argv, "livepose run")
    except Exception:
        # a job crashed with a bug: every job of the batch ran, but Hydra raises before the
        # sweep's end hook; the failed folders are named all the same, then the crash is shown
        _print_failed(SweepFailures.close_after_crash())
        raise
    if _print_failed(SweepFailures.failed):  # a sweep: every failed job, whichever process ran it
        return 1
    if errors:
        raise errors[0]
    return 0


def _print_failed(failed: list) -> bool:
    """Name a sweep's failed job folders on stderr; whether there were any."""
    if not failed:
        return False
    import sys

    shown = failed[:20]
    more = f"\n  ... and {len(failed) - len(shown)} more" if len(failed) > len(shown) else ""
    print(f"livepose run: {len(failed)} job(s) of this sweep failed (the others went on); each folder's "
          f"{FAILURE_FILE} says why (or the sweep folder's {SWEEP_FAILURE_FILE}, for a folder that could not "
          "be written):\n  " + "\n  ".join(shown) + more, file=sys.stderr, flush=True)
    return True
