"""``livepose bench render``: per-frame time of the synthetic scene renderer.

Renders ``frames`` views spread along the default camera path of ``dataset.scene`` at
each size in ``sizes`` and reports the mean / median / p90 wall time per frame, split
into ray generation, Open3D ray casting and shading. The goal is well under 20 ms per
640x480 frame; the figures depend on how many cores are free (Open3D casts rays on all
of them, shading uses a small thread pool).
"""

from __future__ import annotations

import json
import os
import platform
import time
from typing import Sequence

import numpy as np

from livepose.core.errors import ConfigError


def run(cfg) -> dict:
    """Time the renderer; returns the JSON-able result."""
    from livepose.core.datasets import open_dataset
    from livepose.core.datasets.synthetic import SyntheticDataset, synthetic_intrinsics

    dataset = open_dataset(cfg.dataset)
    if not isinstance(dataset, SyntheticDataset):
        raise ConfigError(f"bench render times the synthetic renderer; dataset={dataset.name} is not synthetic")
    n = int(cfg.frames)
    if n < 1:
        raise ConfigError(f"bench render: frames must be >= 1, got {n}")
    poses = dataset.gt_poses
    idx = np.linspace(0, len(poses) - 1, n).round().astype(int)
    rows = []
    hfov = float(cfg.dataset.get("hfov_deg", 65.0) or 65.0)
    for hw in cfg.sizes:
        h, w = int(hw[0]), int(hw[1])
        K = synthetic_intrinsics(h, w, hfov)
        for i in range(int(cfg.warmup)):
            dataset.render(poses[idx[i % n]], K=K, size=(h, w))
        per_frame = []
        parts: dict = {}
        for i in idx:
            t0 = time.perf_counter()
            dataset.renderer.render(poses[i], K, h, w, timings=parts)
            per_frame.append(time.perf_counter() - t0)
        ms = np.array(per_frame) * 1e3
        rows.append({
            "height": h, "width": w, "frames": n,
            "mean_ms": float(ms.mean()), "median_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90)),
            "rays_ms": 1e3 * parts["rays_s"] / n, "raycast_ms": 1e3 * parts["raycast_s"] / n, "shade_ms": 1e3 * parts["shade_s"] / n,
            "fps": float(1e3 / ms.mean()),
        })
    import open3d

    return {
        "bench": "render",
        "scene": dataset.scene,
        "triangles": int(len(dataset.room.faces)),
        "results": rows,
        "cpu_count": os.cpu_count(),
        "load_avg_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "machine": platform.processor() or platform.machine(),
        "open3d": open3d.__version__,
    }


def main(argv: Sequence[str]) -> int:
    from livepose.core.config import compose

    cfg = compose("bench_render", list(argv))
    res = run(cfg)
    print(f"render benchmark: synthetic {res['scene']} ({res['triangles']} triangles), {res['cpu_count']} CPUs, load {res['load_avg_1m']}")
    print(f"{'size':>9} | {'mean ms':>8} | {'median':>7} | {'p90':>7} | {'rays':>6} | {'raycast':>7} | {'shade':>6} | {'fps':>6}")
    print("-" * 78)
    for r in res["results"]:
        print(f"{r['width']:>4}x{r['height']:<4} | {r['mean_ms']:8.2f} | {r['median_ms']:7.2f} | {r['p90_ms']:7.2f} | "
              f"{r['rays_ms']:6.2f} | {r['raycast_ms']:7.2f} | {r['shade_ms']:6.2f} | {r['fps']:6.1f}")
    print(json.dumps(res))
    return 0
