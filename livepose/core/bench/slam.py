"""``livepose bench slam [overrides]``: time the online SLAM per frame and score its stream.

Every frame is read from the dataset and given to the SLAM in order, as ``livepose run``
does; the wall time of each step (reading included) is recorded, and the CPU time of
the process. The stream is then scored against the ground truth (ATE of the initial
and of the final estimate of each frame; see
:mod:`livepose.core.posestream.accuracy`) and summarised like ``posestream stats``.
The goal is at most 100 ms per frame on a 2-core machine, 33 ms (30 Hz) the aim; the
load average is printed beside the figures because other processes inflate them.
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
    """Run the SLAM over the dataset; return the JSON-able result."""
    from livepose.core.datasets import open_dataset
    from livepose.core.posestream import make_posestream
    from livepose.core.posestream.online import OnlinePoseStream
    from livepose.core.posestream.ops import stream_stats
    from livepose.core.posestream.accuracy import trajectory_summary

    if str(cfg.posestream.get("name")) != "slam":
        raise ConfigError(f"bench slam times posestream=slam, got posestream={cfg.posestream.get('name')}")
    max_frames = cfg.get("max_frames")
    if max_frames is not None and (isinstance(max_frames, bool) or not isinstance(max_frames, int) or max_frames < 2):
        raise ConfigError(f"bench slam: max_frames must be null or an integer >= 2, got {max_frames!r}")
    load_start = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    dataset = open_dataset(cfg.dataset)
    t0 = time.perf_counter()
    stream = make_posestream(cfg.posestream, dataset)
    setup_s = time.perf_counter() - t0
    if not isinstance(stream, OnlinePoseStream) or getattr(stream, "replaying", False):
        raise ConfigError("bench slam: the stream came from the cache; run with posestream.cache=false")
    n = len(dataset) if max_frames is None else min(len(dataset), int(max_frames))
    from tqdm import tqdm

    step_s = np.zeros(n)
    cpu0 = time.process_time()
    for t in tqdm(range(n), desc=f"slam {dataset.describe()}", unit="frame", mininterval=1.0, dynamic_ncols=True):
        a = time.perf_counter()
        stream.step(t)
        step_s[t] = time.perf_counter() - a
    cpu_s = time.process_time() - cpu0
    issued = stream.issued_so_far()
    gt = np.asarray(dataset.gt_poses[:n])
    st = stream_stats(issued)
    traj = trajectory_summary(issued, gt)
    ms = step_s * 1e3
    status = stream.system.stats()
    import cv2
    import open3d

    return {
        "bench": "slam",
        "dataset": dataset.describe(),
        "n_frames": n,
        "ms_per_frame": float(ms.mean()),
        "ms_per_frame_median": float(np.median(ms)),
        "ms_per_frame_p95": float(np.percentile(ms, 95)),
        "ms_per_frame_max": float(ms.max()),
        "ms_per_frame_read": 1e3 * stream.read_s / n,
        "ms_per_frame_slam": 1e3 * stream.slam_s / n,
        "cpu_ms_per_frame": 1e3 * cpu_s / n,
        "fps": float(1e3 / ms.mean()),
        "setup_s": setup_s,
        "ate_initial_m": traj["ate_initial_m"],
        "ate_final_m": traj["ate_final_m"],
        "frac_valid_final": traj["frac_valid_final"],
        "frac_updated": st["frac_updated"],
        "n_update_events": st["n_update_events"],
        "n_estimates": st["n_estimates"],
        "n_loops": status["n_loops"],
        "n_lost": status["n_lost"],
        "n_keyframes": status["n_keyframes"],
        "cpu_count": os.cpu_count(),
        "load_avg_1m_start": load_start,
        "load_avg_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "machine": platform.processor() or platform.machine(),
        "opencv": cv2.__version__,
        "open3d": open3d.__version__,
    }


def _fmt(v, spec: str = ".3f") -> str:
    return "-" if v is None else format(v, spec)


def main(argv: Sequence[str]) -> int:
    from livepose.core.config import compose

    cfg = compose("bench_slam", list(argv))
    res = run(cfg)
    print(f"slam benchmark: {res['dataset']}, {res['n_frames']} frames, {res['cpu_count']} CPUs, "
          f"load {_fmt(res['load_avg_1m_start'], '.2f')} -> {_fmt(res['load_avg_1m'], '.2f')}")
    print(f"  wall per frame   mean {res['ms_per_frame']:7.1f} ms   median {res['ms_per_frame_median']:7.1f}   "
          f"p95 {res['ms_per_frame_p95']:7.1f}   max {res['ms_per_frame_max']:7.1f}   ({res['fps']:.1f} frames/s)")
    print(f"    reading frames {res['ms_per_frame_read']:7.1f} ms   slam {res['ms_per_frame_slam']:7.1f} ms   "
          f"cpu (all threads) {res['cpu_ms_per_frame']:7.1f} ms")
    print(f"  ATE initial {_fmt(res['ate_initial_m'])} m   final {_fmt(res['ate_final_m'])} m   "
          f"frames updated {100 * res['frac_updated']:.1f}%   loops {res['n_loops']}   lost {res['n_lost']}   "
          f"keyframes {res['n_keyframes']}")
    print(json.dumps(res))
    return 0
