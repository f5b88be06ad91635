"""``livepose bench growth [frames=1000,2000,4000] [strategies=deintegrate,from_scratch] [run overrides]``:
how the cost of following pose updates grows with the scene.

For each length N, the synthetic room walked at the default pace (``dataset.loops`` =
3 N / 1000 laps, at most 10, unless given) with the simulated stream; for each strategy
one ``livepose run`` without evaluation (``eval.enabled=false``). Prints, per length, the
keyframes, bundles and bundle updates (the same for every strategy: the filter decides
them) and each strategy's reconstruction time ``recon_s`` (the method's own integrate /
de-integrate / rebuild time, as the runner measures it) and the CPU seconds of the run,
then one JSON line. Extra ``key=value`` arguments go to every run
(``posestream.preset=severe``, ``method=...``); ``--out DIR`` keeps the run directories.
docs/data.md has the table for the simulator before and after issue 23.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile
import time
from pathlib import Path
from typing import Any, Sequence

from livepose.core.errors import ConfigError

DEFAULTS = ["dataset=synthetic", "posestream=simulated", "method=rgbd", "eval.enabled=false", "save_meshes=false"]


def _cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def _ints(text: str, what: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ConfigError(f"bench growth: {what} must be a comma list of integers, got {text!r}") from None
    if not values or any(v < 2 for v in values):
        raise ConfigError(f"bench growth: {what} must be integers >= 2, got {text!r}")
    return values


def main(argv: Sequence[str]) -> int:
    from livepose.core.config import compose
    from livepose.core.runner import run_online

    parser = argparse.ArgumentParser(prog="livepose bench growth", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default=None, help="keep the run directories here (default: a temporary folder)")
    args, extra = parser.parse_known_args(list(argv))
    opts = {}
    overrides = []
    for a in extra:
        if "=" not in a:
            raise ConfigError(f"bench growth: expected frames=..., strategies=... or run overrides KEY=VALUE, got {a!r}")
        key = a.split("=", 1)[0]
        if key in ("frames", "strategies"):
            opts[key] = a.split("=", 1)[1]
        else:
            overrides.append(a)
    lengths = _ints(opts.get("frames", "1000,2000,4000"), "frames")
    strategies = [s for s in opts.get("strategies", "deintegrate,from_scratch").split(",") if s]
    given = {o.split("=", 1)[0].lstrip("+~") for o in overrides}
    base = [d for d in DEFAULTS if d.split("=", 1)[0] not in given] + overrides
    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="livepose-bench-growth-"))
    rows: list[dict[str, Any]] = []
    for n in lengths:
        length = [f"dataset.n_frames={n}"] + ([] if "dataset.loops" in given else [f"dataset.loops={min(3.0 * n / 1000.0, 10.0):g}"])
        row: dict[str, Any] = {"frames": n}
        for strategy in strategies:
            cfg = compose("run", [*base, *length, f"strategy={strategy}"])
            t0, c0 = time.perf_counter(), _cpu_s()
            m = run_online(cfg, root / f"{n}_{strategy}")
            wall, cpu = time.perf_counter() - t0, _cpu_s() - c0
            # the filter issues the same updates for every strategy; no_updates logs them as skipped
            issued = int(m["n_bundles_update"]) + int(m["n_skipped"] if strategy == "no_updates" else 0)
            row.update(loops=float(cfg.dataset.loops), keyframes=m["n_keyframes"], bundles=m["n_bundles_new"], updates=max(issued, row.get("updates", 0)))
            row[f"{strategy}_recon_s"] = float(m["recon_s"])
            row[f"{strategy}_cpu_s"] = cpu
            row[f"{strategy}_wall_s"] = wall
        row["updates_per_bundle"] = row["updates"] / row["bundles"] if row.get("bundles") else 0.0
        rows.append(row)
        print(json.dumps(row), flush=True)
    head = f"{'frames':>6} | {'laps':>5} | {'keyframes':>9} | {'bundles':>7} | {'updates':>7} | {'per bundle':>10} | " + " | ".join(f"{s} recon_s (CPU s)" for s in strategies)
    print("\n" + head)
    for r in rows:
        cells = " | ".join(f"{r[s + '_recon_s']:>8.2f} ({r[s + '_cpu_s']:.1f})".rjust(len(s) + 16) for s in strategies)
        print(f"{r['frames']:>6} | {r['loops']:>5g} | {r['keyframes']:>9} | {r['bundles']:>7} | {r['updates']:>7} | {r['updates_per_bundle']:>10.2f} | {cells}")
    print(json.dumps({"bench": "growth", "rows": rows, "overrides": base, "load_avg_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None}))
    return 0
