"""How far Atlas's local TSDF re-prediction is from the original's whole-volume pass.

    PYTHONPATH=. python benchmarks/atlas_reprediction.py OUT_DIR [run overrides]
    e.g. python benchmarks/atlas_reprediction.py /tmp/atlas_dtsdf strategy=deintegrate

Runs ``livepose run method=atlas`` (one torch thread, no evaluation) with a callback that,
at every step with an update event and at the end, flushes the deferred local
re-prediction and compares the scene TSDF with ``AtlasReconstruction.predict_full()``
over the same features: the mean |d tsdf| (units of the truncation) over the observed
voxels. Prints one JSON line. Figures: docs/atlas.md.
"""

from __future__ import annotations

import json
import sys

import numpy as np


def mean_abs_difference(rec) -> tuple[float, int]:
    """Mean |local - full| over observed voxels, and their number."""
    rec.dense_tsdf()  # flush the deferred local re-prediction
    whole = rec.predict_full()
    lo, _ = rec.block_bounds()
    b = rec.block_size
    total, n = 0.0, 0
    for key, block in rec.tsdf_blocks.items():
        r = [(key[i] - int(lo[i])) * b for i in range(3)]
        full = whole[r[0]:r[0] + b, r[1]:r[1] + b, r[2]:r[2] + b]
        observed = rec.volume.voxel_counts(key).numpy() > 0
        total += float(np.abs(block - full)[observed].sum())
        n += int(observed.sum())
    return total / max(n, 1), n


def main(argv: list[str]) -> int:
    from livepose.core.callbacks import RunCallback
    from livepose.core.config import compose
    from livepose.core.runner import run_online

    if not argv:
        print(__doc__)
        return 2
    out, overrides = argv[0], argv[1:]
    at_updates: list[float] = []

    class Probe(RunCallback):
        def on_step(self, ctx, t, events):
            if any(e.kind == "update" for e in events):
                at_updates.append(mean_abs_difference(ctx.session.reconstruction)[0])

        def on_run_end(self, ctx, metrics):
            final, n = mean_abs_difference(ctx.session.reconstruction)
            print(json.dumps({"overrides": overrides, "n_update_steps": len(at_updates),
                              "mean_abs_dtsdf_at_updates": float(np.mean(at_updates)) if at_updates else None,
                              "final_mean_abs_dtsdf": final, "observed_voxels": n}))

    cfg = compose("run", ["method=atlas", "method.threads=1", "eval.enabled=false", "save_meshes=false", *overrides])
    run_online(cfg, out, callbacks=[Probe()])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
