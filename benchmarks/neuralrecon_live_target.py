"""How far NeuralRecon's training targets are apart: integrated vs live, and live at a frame stride.

    PYTHONPATH=. python benchmarks/neuralrecon_live_target.py [SEED] [N_CALLS] [STRIDE]
    e.g. PYTHONPATH=. python benchmarks/neuralrecon_live_target.py 11 12 4

Records the scheduler trace of the synthetic room SEED (400 frames, the training's default
``simulated`` / ``scannet_like`` stream and filter) as ``livepose train method=neuralrecon``
does, replays it keeping the bundles integrated after each call, and at N_CALLS calls
spread over the trace places the fragment volume of the call's bundle (the shipped
network's 32^3 at 8 cm) and fuses, at its voxel centres (the finest level; truncation 3
voxels), the three targets of ``method.train.target`` (docs/neuralrecon.md): integrated,
live (every frame up to t) and live with ``method.train.live_stride=STRIDE``. Prints, per
pair, the mean |d tsdf| over the voxels where either target is near a surface (|tsdf| < 1)
and the share of those voxels whose occupancy (|tsdf| < 1) differs; the last line is JSON.
"""

from __future__ import annotations

import json
import sys

import numpy as np


def main(seed: int = 11, n_calls: int = 12, stride: int = 4) -> dict:
    from livepose.core.datasets import open_dataset
    from livepose.core.plugins import get_posestream
    from livepose.core.training.data import SceneCache
    from livepose.plugins.neuralrecon.config import NeuralReconTrainConfig
    from livepose.plugins.neuralrecon.geometry import fuse_tsdf_at, place_fragment_volume
    from livepose.plugins.neuralrecon.train import _Scene, live_views, record_trace

    net = NeuralReconTrainConfig().model
    size = (net.image_height, net.image_width)
    dataset = open_dataset({"name": "synthetic", "seed": seed})
    posestream = dict(NeuralReconTrainConfig().posestream)
    stream = get_posestream(posestream["name"]).make(posestream, dataset)
    trace = record_trace(stream, len(dataset))
    cache = SceneCache(dataset, size)
    every = _Scene(cache, trace, stream=stream, n_frames=len(dataset))
    strided = _Scene(cache, trace, stream=stream, n_frames=len(dataset), live_stride=stride)
    picks = set(np.linspace(0, len(trace) - 1, n_calls).round().astype(int).tolist())
    trunc = 3.0 * net.voxel_size
    grid = np.stack(np.meshgrid(*[np.arange(net.n_vox)] * 3, indexing="ij"), -1).reshape(-1, 3)
    integrated: dict[int, np.ndarray] = {}
    pairs = {"integrated-live": [], f"live-live_stride{stride}": []}
    for j, call in enumerate(trace):
        if call.op == "integrate":
            integrated.update({i: p for i, p in zip(call.frames, call.poses)})
        else:
            for i in call.frames:
                integrated.pop(i, None)
        if j not in picks:
            continue
        ks = np.stack([cache.frame(i).intrinsics for i in call.frames])
        origin = place_fragment_volume(ks, call.poses, size, net.n_vox, net.voxel_size, net.max_depth,
                                       net.z_placement, net.floor_z)
        points = (origin + grid + 0.0) * net.voxel_size

        def fused(frames, poses):
            return fuse_tsdf_at(points, [cache.frame(i).depth for i in frames],
                                [cache.frame(i).intrinsics for i in frames], np.asarray(poses), trunc, net.max_depth)

        a = fused(list(integrated), [integrated[i] for i in integrated]) if integrated else np.ones(len(points))
        b = fused(*live_views(every, call.t))
        c = fused(*live_views(strided, call.t))
        for key, (x, y) in zip(pairs, ((a, b), (b, c))):
            near = (np.abs(x) < 1) | (np.abs(y) < 1)
            if near.any():
                pairs[key].append((float(np.abs(x - y)[near].mean()),
                                   float(((np.abs(x) < 1) != (np.abs(y) < 1))[near].mean()), int(near.sum())))
    out = {"seed": seed, "calls": len(picks), "stride": stride}
    for key, rows in pairs.items():
        r = np.array(rows)
        out[key] = {"mean_abs_dtsdf": round(float(r[:, 0].mean()), 4), "occupancy_differs": round(float(r[:, 1].mean()), 4),
                    "near_voxels_mean": int(r[:, 2].mean())}
        print(f"{key:24s} mean |d tsdf| {out[key]['mean_abs_dtsdf']:.4f}  occupancy differs "
              f"{out[key]['occupancy_differs']:.3f}  ({out[key]['near_voxels_mean']} near-surface voxels per call)")
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main(*[int(a) for a in sys.argv[1:4]])
