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
        log.error("%s", exc)
        errors.append(exc)
        return None
    except OSError as exc:  # not through livepose's own writers (e.g. a plugin's file)
        error = OutputError(f"{exc.filename or out_dir}: {exc.strerror or exc}")
        log.error("%s", error)
        errors.append(error)
        return None
    from livepose.core.evaluation import format_table

    print(f"\n{out_dir}\n{format_table([metrics])}\n", flush=True)
    return metrics.get("fscore")


def main(argv: list[str]) -> int:
    from livepose.core.config import hydra_app

    check_group_names(argv)
    errors: list = []
    hydra_app("run", lambda cfg: run_task(cfg, errors), argv, "livepose run")
    if errors:
        raise errors[0]
    return 0
