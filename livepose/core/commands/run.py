"""``livepose run [overrides]``: one online reconstruction + evaluation (``-m`` sweeps).

Each job writes its run directory (hydra's output dir) through
:func:`livepose.core.runner.run_online`, prints the one-row table and returns the
F-score, so hydra sweepers can optimise it.
"""

from __future__ import annotations

import logging
from typing import Any, Sequence

import livepose.core.config  # noqa: F401  (registers the ${livepose_scene:...} resolver, in launcher workers too)
from livepose.core.errors import LiveposeError, OutputError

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
    from livepose.core.evaluation import format_table

    skipped = " (skipped: it already holds the finished result of this config fingerprint)" if metrics.get("skipped") else ""
    print(f"\n{out_dir}{skipped}\n{format_table([metrics])}\n", flush=True)
    return metrics.get("fscore")


#: written into a job's folder when it fails (a .log file: the folder stays re-runnable, see RunFolder)
FAILURE_FILE = "livepose-error.log"


def _record_failure(out_dir: str, exc: Exception) -> None:
    """Log the error and leave it in the job's folder: a sweep's other jobs go on, and a job run
    by a launcher in another process (joblib, SLURM) still says why it failed."""
    import time
    from pathlib import Path

    log.error("%s", exc)
    try:
        with (Path(out_dir) / FAILURE_FILE).open("a") as fh:
            fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {type(exc).__name__}: {exc}\n")
    except OSError:
        pass  # the folder itself is what failed: the log line above is the record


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
    hydra_app("run", lambda cfg: run_task(cfg, errors), argv, "livepose run")
    if errors:
        raise errors[0]
    return 0
