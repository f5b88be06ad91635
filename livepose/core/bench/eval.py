"""``livepose bench eval [overrides]``: the cost of the online evaluation next to the reconstruction's.

Two replays of the same run config (default: the hololens sample, the rgbd method, a
simulated stream, strategy deintegrate), one after the other:

1. evaluation off (``eval.enabled=false``): the reconstruction run alone. Its wall time
   covers reading frames, the scheduler and the method; ``recon_s`` is the method's own
   time (integrations, de-integrations) as the runner measures it;
2. evaluation on: ``eval_s`` is the time spent in ``OnlineEvaluator.checkpoint`` (live
   GT, trimming, metrics); the wall-time difference of the two runs also counts the
   predicted mesh extracted at each checkpoint for the evaluation.

CPU seconds of the process are reported next to wall seconds: on a shared machine they
are the steadier figure. A short warm-up run comes first (numba kernels, the renderer's
first call). The two replays alternate ``--repeat`` times (3 by default): each figure is
the median over the pairs, and the ratio the median of the pairs' own ratios (one pair
moved by 30% on the shared 2-core VM when its neighbours woke up; ``pairs`` in the JSON
has each). Prints a table, then one JSON line. Extra arguments are ``livepose run`` overrides
(``eval.stride=8``, ``max_frames=100``, ``posestream=static`` ...); ``--out DIR`` keeps
the two run directories (default: a temporary folder).
"""

from __future__ import annotations

import argparse
import csv
import gc
import json
import os
import platform
import resource
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any, Sequence

DEFAULTS = [
    "dataset=hololens",
    "posestream=simulated",
    "method=rgbd",
    "strategy=deintegrate",
    "save_meshes=false",
]


def _overrides(extra: Sequence[str]) -> list[str]:
    """DEFAULTS, with any group or key the user names replaced by the user's value."""
    keys = {o.split("=", 1)[0].lstrip("+~") for o in extra}
    return [d for d in DEFAULTS if d.split("=", 1)[0] not in keys] + list(extra)


def _sum_rows(path: Path, keys: Sequence[str]) -> dict[str, float]:
    if not path.is_file():
        return {}
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {k[: -len("_ms")] + "_s": sum(float(r[k]) for r in rows if r.get(k) not in (None, "")) / 1000.0 for k in keys}


def _cpu_s() -> float:
    """CPU seconds of this process, all threads (robust to other jobs on a shared machine)."""
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def _one_run(overrides: list[str], out_dir: Path) -> tuple[dict[str, Any], float, float]:
    """(metrics, wall seconds, CPU seconds) of one ``run_online``."""
    from livepose.core.config import compose
    from livepose.core.runner import run_online

    cfg = compose("run", [*overrides, "overwrite=true"])  # a kept --out folder is measured again, never skipped
    gc.collect()  # the last run's garbage is freed here, not inside this run's figures
    t0, c0 = time.perf_counter(), _cpu_s()
    metrics = run_online(cfg, out_dir)
    return metrics, time.perf_counter() - t0, _cpu_s() - c0


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="livepose bench eval", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default=None, help="keep the two run directories here (default: a temporary folder)")
    parser.add_argument("--repeat", type=int, default=3, help="pairs of runs (eval off, eval on) whose medians are reported (default 3)")
    args, extra = parser.parse_known_args(argv)
    from livepose.core.evaluation.metrics import METRIC_KEYS
    if args.repeat < 1:
        parser.error(f"--repeat: expected a positive number of pairs, got {args.repeat}")
    overrides = _overrides(extra)
    base = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="livepose-bench-eval-"))
    base.mkdir(parents=True, exist_ok=True)

    # warm-up (numba kernels, the renderer's first call, imports): not part of the figures
    _one_run([*overrides, "max_frames=24", "eval.enabled=true"], base / "warmup")
    pairs, part_runs = [], []
    for _ in range(args.repeat):
        recon, r_wall, r_cpu = _one_run([*overrides, "eval.enabled=false"], base / "recon_only")
        full, f_wall, f_cpu = _one_run([*overrides, "eval.enabled=true"], base / "with_eval")
        pairs.append({"recon_method_s": float(recon.get("recon_s") or 0.0), "recon_run_wall_s": r_wall, "recon_run_cpu_s": r_cpu,
                      "eval_s": float(full.get("eval_s") or 0.0), "eval_run_wall_s": f_wall, "eval_run_cpu_s": f_cpu,
                      "eval_overhead_cpu_s": f_cpu - r_cpu, "eval_over_recon_run_cpu": (f_cpu - r_cpu) / r_cpu if r_cpu else None,
                      "fscore": full.get("fscore"), "scores": {k: full.get(k) for k in (*METRIC_KEYS, *(f"final_{m}" for m in METRIC_KEYS))}})
        part_runs.append(_sum_rows(
            base / "with_eval" / "checkpoints.csv",
            ("gt_fuse_ms", "gt_mesh_ms", "trim_cull_ms", "trim_render_ms", "trim_fuse_ms", "trim_mesh_ms", "metrics_ms"),
        ))

    # the same run must score the same (every metric, not only the F-score): never report one of them
    if len({repr(sorted(p["scores"].items())) for p in pairs}) > 1:
        raise RuntimeError(f"livepose bench eval: the {args.repeat} runs of one config scored differently: "
                           f"{[p['scores'] for p in pairs]}")

    def median(key: str) -> Any:
        values = [p[key] for p in pairs if p[key] is not None]
        return float(statistics.median(values)) if values else None

    parts = {k: float(statistics.median(run[k] for run in part_runs)) for k in part_runs[0]} if part_runs[0] else {}
    recon = {"recon_s": median("recon_method_s")}
    recon_wall, recon_cpu, full_wall, full_cpu = (median(k) for k in ("recon_run_wall_s", "recon_run_cpu_s", "eval_run_wall_s", "eval_run_cpu_s"))
    n_ck = int(full.get("n_checkpoints") or 0)
    eval_s = median("eval_s")
    result = {
        "bench": "eval",
        "overrides": overrides,
        "dataset": full.get("dataset"),
        "scene": full.get("scene"),
        "n_frames": full.get("n_frames"),
        "n_checkpoints": n_ck,
        "n_bundles_new": full.get("n_bundles_new"),
        "n_bundles_update": full.get("n_bundles_update"),
        "recon_method_s": float(recon.get("recon_s") or 0.0),
        "recon_run_wall_s": recon_wall,
        "eval_s": eval_s,
        "eval_ms_per_checkpoint": 1000.0 * eval_s / n_ck if n_ck else None,
        "eval_run_wall_s": full_wall,
        "eval_overhead_wall_s": full_wall - recon_wall,
        "recon_run_cpu_s": recon_cpu,
        "eval_run_cpu_s": full_cpu,
        "eval_overhead_cpu_s": median("eval_overhead_cpu_s"),
        "eval_over_recon_run_cpu": median("eval_over_recon_run_cpu"),
        "eval_over_recon_method": eval_s / float(recon.get("recon_s") or float("nan")) if recon.get("recon_s") else None,
        "eval_over_recon_run": eval_s / recon_wall if recon_wall else None,
        "fscore": full.get("fscore"),
        "chamfer": full.get("chamfer"),
        "parts_s": parts,
        "repeat": args.repeat,
        "pairs": pairs,
        "threads": os.environ.get("OMP_NUM_THREADS", "default"),
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "runs": str(base),
    }
    print(f"livepose bench eval: {full.get('dataset')}:{full.get('scene')}, {full.get('n_frames')} frames, {n_ck} checkpoints "
          f"({full.get('n_bundles_new')} new, {full.get('n_bundles_update')} update bundles)")
    print("| what | seconds |")
    print("|:--|--:|")
    print(f"| reconstruction, method time (recon_s) | {result['recon_method_s']:.2f} |")
    print(f"| reconstruction run, eval off (wall) | {recon_wall:.2f} |")
    print(f"| evaluation (eval_s, in OnlineEvaluator) | {eval_s:.2f} |")
    for k, v in parts.items():
        print(f"|   {k[:-2]} | {v:.2f} |")
    print(f"| run with evaluation (wall) | {full_wall:.2f} |")
    print(f"| evaluation overhead (wall difference) | {full_wall - recon_wall:.2f} |")
    print(f"| reconstruction run, eval off (CPU) | {recon_cpu:.2f} |")
    print(f"| evaluation overhead (CPU difference) | {result['eval_overhead_cpu_s']:.2f} |")
    print(f"| evaluation overhead / reconstruction run (CPU) | {result['eval_over_recon_run_cpu']:.2f} |")
    if args.repeat > 1:
        print(f"(medians of {args.repeat} pairs; their ratios: "
              + ", ".join(f"{p['eval_over_recon_run_cpu']:.2f}" for p in pairs if p['eval_over_recon_run_cpu'] is not None) + ")")
    print(json.dumps(result))
    return 0
