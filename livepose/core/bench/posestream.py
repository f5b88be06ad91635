"""``livepose bench posestream [lines=N]``: write and read a LivePose pose-stream file of N lines.

The stream is random but valid (sorted issuing indices, full-precision coefficients, a
few lost estimates), so the timings are those of the parser on realistic 17-digit
numbers. The round trip is checked to be exact.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from livepose.core.errors import ConfigError


def random_rotations(rng: np.random.Generator, m: int) -> np.ndarray:
    """(m, 3, 3) random rotations (QR of Gaussian matrices, signs fixed to det +1)."""
    q, r = np.linalg.qr(rng.standard_normal((m, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    q[np.linalg.det(q) < 0, :, 0] *= -1
    return q


def main(argv: Sequence[str]) -> int:
    from livepose.core.posestream.fileformat import read_posestream, write_posestream
    from livepose.core.posestream.stream import PoseStream

    opts = dict(a.split("=", 1) for a in argv if "=" in a)
    unknown = sorted(set(opts) - {"lines", "frames", "seed"})
    if unknown or any("=" not in a for a in argv):
        raise ConfigError(f"bench posestream: options are lines=N frames=N seed=N, got {list(argv)}")
    m = int(opts.get("lines", 2_000_000))
    n = int(opts.get("frames", max(2, m // 100)))
    rng = np.random.default_rng(int(opts.get("seed", 0)))
    issued = np.sort(rng.integers(0, n, m))
    frame = np.minimum(issued, rng.integers(0, n, m))
    poses = np.tile(np.eye(4), (m, 1, 1))
    poses[:, :3, :3] = random_rotations(rng, m)  # full-precision floats; the reader checks they are rotations
    poses[:, :3, 3] = rng.standard_normal((m, 3))
    poses[rng.integers(0, m, max(1, m // 1000)), :3, :] = np.nan
    stream = PoseStream(issued=issued, frame=frame, poses=poses)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "stream.txt"
        t0 = time.perf_counter()
        write_posestream(path, stream)
        t1 = time.perf_counter()
        back = read_posestream(path)
        t2 = time.perf_counter()
        size = path.stat().st_size
    exact = bool(np.array_equal(back.issued, issued) and np.array_equal(back.frame, frame) and np.array_equal(back.poses, poses, equal_nan=True))
    res = {
        "bench": "posestream", "lines": m, "frames": n, "file_mb": size / 1e6,
        "write_s": t1 - t0, "read_s": t2 - t1, "read_lines_per_s": m / (t2 - t1), "round_trip_exact": exact,
        "load_avg_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }
    print(f"pose-stream file: {m} lines, {size / 1e6:.1f} MB")
    print(f"  write  {res['write_s']:7.2f} s")
    print(f"  read   {res['read_s']:7.2f} s   ({res['read_lines_per_s'] / 1e6:.2f} M lines/s)   round trip exact: {exact}")
    print(json.dumps(res))
    return 0 if exact else 1
