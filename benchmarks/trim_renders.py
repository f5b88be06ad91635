"""The trim's renders of a real run, captured once and replayed: a check that a renderer change gives the same depths, and its speed.

    PYTHONPATH=. python benchmarks/trim_renders.py capture FILE.npz [run overrides]
    PYTHONPATH=. python benchmarks/trim_renders.py replay FILE.npz [--repeat N]

``capture`` runs ``livepose bench eval``'s reconstruction (the hololens sample, rgbd,
simulated stream, deintegrate, evaluation on; extra arguments are ``livepose run``
overrides) and keeps, at every third checkpoint with more than 20 renders, what the trim
hands its renderer (``iter_depths``: the predicted mesh, the scaled cameras, the pixel lists
of partial re-renders), with the depths it got back. ``replay`` renders every captured view
again with the current renderer and prints how many views differ from the captured depths
(0 is the only acceptable answer for an exact change), the CPU seconds of whole and
partial renders, and one JSON line. The file holds plain arrays (``np.load`` with
``allow_pickle=False``); it is made on the machine and is not part of the repository.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

DEFAULTS = ["dataset=hololens", "posestream=simulated", "method=rgbd", "strategy=deintegrate", "save_meshes=false"]


def capture(out: Path, overrides: list[str]) -> dict:
    from livepose.core.config import compose
    from livepose.core.evaluation import trim
    from livepose.core.runner import run_online

    calls: list[tuple] = []
    original = trim.iter_depths

    def spy(mesh, cameras, pixels=None, threads=1):
        depths = list(original(mesh, cameras, pixels, threads))
        if len(cameras) > 20:
            calls.append((np.asarray(mesh.vertices).copy(), np.asarray(mesh.faces).copy(), list(cameras),
                          None if pixels is None else list(pixels), depths))
        yield from depths

    trim.iter_depths = spy
    try:
        keys = {o.split("=", 1)[0] for o in overrides}
        cfg = compose("run", [d for d in DEFAULTS if d.split("=", 1)[0] not in keys] + overrides + ["overwrite=true"])
        run_online(cfg, Path(tempfile.mkdtemp(prefix="livepose-trim-renders-")))
    finally:
        trim.iter_depths = original
    kept = calls[::3]
    arrays: dict[str, np.ndarray] = {"n_calls": np.array(len(kept))}
    n_views = 0
    for c, (v, f, cams, pixels, depths) in enumerate(kept):
        arrays[f"c{c}_vertices"], arrays[f"c{c}_faces"] = v, f
        arrays[f"c{c}_n_views"] = np.array(len(cams))
        for i, ((K, P, hw), depth) in enumerate(zip(cams, depths)):
            arrays[f"c{c}_v{i}_K"], arrays[f"c{c}_v{i}_pose"] = np.asarray(K), np.asarray(P)
            arrays[f"c{c}_v{i}_hw"] = np.asarray(hw, dtype=np.int64)
            pix = None if pixels is None else pixels[i]
            if pix is not None:
                arrays[f"c{c}_v{i}_pixels"] = np.asarray(pix, dtype=np.int64)
            arrays[f"c{c}_v{i}_depth"] = np.asarray(depth)
            n_views += 1
    np.savez_compressed(out, **arrays)
    return {"capture": str(out), "n_meshes": len(kept), "n_views": n_views}


def replay(path: Path, repeat: int = 3) -> dict:
    from livepose.core.evaluation.render import MeshForRendering, render_depth

    data = np.load(path, allow_pickle=False)
    jobs = []
    for c in range(int(data["n_calls"])):
        views = []
        for i in range(int(data[f"c{c}_n_views"])):
            key = f"c{c}_v{i}_pixels"
            views.append((data[f"c{c}_v{i}_K"], data[f"c{c}_v{i}_pose"], tuple(int(x) for x in data[f"c{c}_v{i}_hw"]),
                          data[key] if key in data.files else None, data[f"c{c}_v{i}_depth"]))
        jobs.append((data[f"c{c}_vertices"], data[f"c{c}_faces"], views))
    first = MeshForRendering(jobs[0][0], jobs[0][1])  # compile / load the kernels outside the figures
    K, P, hw, _, _ = jobs[0][2][0]
    render_depth(first, K, P, hw), render_depth(first, K, P, hw, np.arange(4))
    best = {"prepare_s": np.inf, "whole_s": np.inf, "partial_s": np.inf}
    n_differ = n_whole = n_partial = 0
    for _ in range(max(1, repeat)):
        times = {"prepare_s": 0.0, "whole_s": 0.0, "partial_s": 0.0}
        n_differ = n_whole = n_partial = 0
        for v, f, views in jobs:
            t0 = time.process_time()
            mesh = MeshForRendering(v, f)
            times["prepare_s"] += time.process_time() - t0
            for K, P, hw, pix, want in views:
                t0 = time.process_time()
                got = render_depth(mesh, K, P, hw, pix)
                dt = time.process_time() - t0
                times["whole_s" if pix is None else "partial_s"] += dt
                n_whole += pix is None
                n_partial += pix is not None
                n_differ += not np.array_equal(got, want)
        best = {k: min(best[k], times[k]) for k in best}
    return {"replay": str(path), "n_views": n_whole + n_partial, "n_whole": n_whole, "n_partial": n_partial,
            "n_views_differing": n_differ, **best,
            "whole_ms_per_view": 1000 * best["whole_s"] / max(n_whole, 1),
            "partial_ms_per_view": 1000 * best["partial_s"] / max(n_partial, 1)}


def main(argv: list[str]) -> int:
    if len(argv) < 2 or argv[0] not in ("capture", "replay"):
        print(__doc__)
        return 2
    path = Path(argv[1])
    if argv[0] == "capture":
        result = capture(path, argv[2:])
    else:
        repeat = int(argv[argv.index("--repeat") + 1]) if "--repeat" in argv else 3
        result = replay(path, repeat)
        print(f"{result['n_views']} views ({result['n_whole']} whole, {result['n_partial']} partial): "
              f"{result['n_views_differing']} differ from the captured depths; CPU whole {result['whole_s']:.3f} s, "
              f"partial {result['partial_s']:.3f} s, meshes prepared {result['prepare_s']:.3f} s (best of {repeat})")
    print(json.dumps(result))
    return 1 if result.get("n_views_differing") else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
