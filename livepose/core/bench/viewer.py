"""``livepose bench viewer [reps=3] [overrides]``: what ``viewer=rerun`` costs a run.

Replays the same run config (default: the hololens sample, rgbd, the simulated stream,
strategy deintegrate, the default evaluation) ``reps`` times without a viewer and ``reps``
times with ``viewer=rerun`` writing a recording, in alternating order (none, rerun; then
rerun, none; ...) so that a drifting machine load hits both alike. Reported per mode: the
median wall time of the runs (metrics.json's ``wall_s``) and of the process CPU seconds;
for the viewer also the seconds spent in its own hooks (it measures them) and the size of
the recording. The goal (issue 19): the viewer costs at most 20 % of the run's wall time.
A warm-up run comes first (numba kernels). Prints a table, then one JSON line. Extra
arguments are ``livepose run`` overrides (``viewer.images=false``, ``max_frames=100``,
...); ``--out DIR`` keeps the run folders and the recordings (default: a temporary folder).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any, Sequence

from livepose.core.errors import ConfigError

DEFAULTS = ["dataset=hololens", "posestream=simulated", "method=rgbd", "strategy=deintegrate", "save_meshes=false"]


def _cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def main(argv: Sequence[str]) -> int:
    from livepose.core.config import compose, get
    from livepose.core.runner import run_online
    from livepose.core.viewer import make_viewer

    parser = argparse.ArgumentParser(prog="livepose bench viewer", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default=None, help="keep the run folders and recordings here (default: a temporary folder)")
    args, extra = parser.parse_known_args(list(argv))
    reps, overrides = 3, []
    for a in extra:
        if a.startswith("reps="):
            try:
                reps = int(a.split("=", 1)[1])
            except ValueError:
                reps = 0
            if reps < 1:
                raise ConfigError(f"bench viewer: reps must be an integer >= 1, got {a.split('=', 1)[1]!r}")
        elif "=" in a:
            overrides.append(a)
        else:
            raise ConfigError(f"bench viewer: expected reps=N or run overrides KEY=VALUE, got {a!r}")
    given = {o.split("=", 1)[0].lstrip("+~") for o in overrides}
    base = [d for d in DEFAULTS if d.split("=", 1)[0] not in given] + [o for o in overrides if not o.startswith("viewer")]
    viewer_overrides = ["viewer=rerun", *[o for o in overrides if o.startswith("viewer.")]]
    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="livepose-bench-viewer-"))
    load_start = os.getloadavg()[0] if hasattr(os, "getloadavg") else None

    run_online(compose("run", [*base, "max_frames=30", "eval.enabled=false"]), root / "warmup")
    results: dict[str, list[dict[str, Any]]] = {"none": [], "rerun": []}
    for rep in range(reps):
        for mode in (("none", "rerun") if rep % 2 == 0 else ("rerun", "none")):
            out = root / f"{mode}_{rep}"
            rrd = root / f"run_{rep}.rrd"
            callbacks = []
            if mode == "rerun":
                node = compose("run", [*base, *viewer_overrides, f"viewer.save={rrd}"]).viewer
                callbacks = make_viewer(node)  # the runner builds the same object from cfg.viewer
            cfg = compose("run", base)
            c0 = _cpu_s()
            t0 = time.perf_counter()
            m = run_online(cfg, out, callbacks=callbacks)
            row = {"rep": rep, "wall_s": float(m["wall_s"]), "elapsed_s": time.perf_counter() - t0,
                   "cpu_s": _cpu_s() - c0, "fscore": m["fscore"], "n_checkpoints": m["n_checkpoints"],
                   "n_keyframes": m["n_keyframes"]}
            if mode == "rerun":
                row.update(viewer_hooks_s=callbacks[0].seconds, rrd_mb=rrd.stat().st_size / 2**20)
            results[mode].append(row)
            print(json.dumps({"mode": mode, **row}), flush=True)

    def median(mode: str, key: str) -> float:
        return statistics.median(r[key] for r in results[mode])

    summary: dict[str, Any] = {
        "bench": "viewer", "reps": reps, "overrides": base, "viewer": viewer_overrides,
        "wall_s_none": median("none", "wall_s"), "wall_s_rerun": median("rerun", "wall_s"),
        "cpu_s_none": median("none", "cpu_s"), "cpu_s_rerun": median("rerun", "cpu_s"),
        "viewer_hooks_s": median("rerun", "viewer_hooks_s"), "rrd_mb": median("rerun", "rrd_mb"),
        "n_checkpoints": results["none"][0]["n_checkpoints"], "n_keyframes": results["none"][0]["n_keyframes"],
        "same_fscore": len({r["fscore"] for rs in results.values() for r in rs}) == 1,
        "load_avg_1m_start": load_start, "load_avg_1m_end": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs", "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }
    summary["overhead_wall"] = summary["wall_s_rerun"] / summary["wall_s_none"] - 1.0
    summary["overhead_cpu"] = summary["cpu_s_rerun"] / summary["cpu_s_none"] - 1.0
    summary["hooks_share"] = summary["viewer_hooks_s"] / summary["wall_s_rerun"]
    print(f"\n{'mode':>6} | {'wall s (median)':>15} | {'CPU s (median)':>14} | {'viewer hooks s':>14} | {'recording MB':>12}")
    print(f"{'none':>6} | {summary['wall_s_none']:>15.2f} | {summary['cpu_s_none']:>14.2f} | {'-':>14} | {'-':>12}")
    print(f"{'rerun':>6} | {summary['wall_s_rerun']:>15.2f} | {summary['cpu_s_rerun']:>14.2f} | "
          f"{summary['viewer_hooks_s']:>14.2f} | {summary['rrd_mb']:>12.1f}")
    print(f"viewer overhead: wall {100 * summary['overhead_wall']:+.1f} %, CPU {100 * summary['overhead_cpu']:+.1f} % "
          f"(goal: <= 20 % of the wall time); hooks {100 * summary['hooks_share']:.1f} % of the run; "
          f"load {load_start} -> {summary['load_avg_1m_end']}")
    print(json.dumps(summary))
    return 0
