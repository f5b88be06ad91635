"""Training FusionNet or PairNet: the plugin's :class:`FusionNetRecipe` (``livepose train method=deepvideomvs``,
``method.network=pair`` for the pair network).

The core (:func:`livepose.core.training.run_recipe`) owns the run folder, seeding (before
the network is built, so two runs with one seed give one network), threads, resume,
BatchNorm recalibration, ``final.pt`` and the float16 export; this module says what only
FusionNet knows: its network and data, its batches, its loss and its validation.

A sample is a short run of keyframes from one training scene, chosen as the keyframe
buffer would (combined pose distance from the previous keyframe); keyframe j > 0 takes
its measurement frames from the earlier ones by the original's penalty. The ConvLSTM
runs along the run, its hidden state warped with the ground-truth depth at 1/32 (as
the original trains). Loss: the original's "L1-inv", mean |1/gt - 1/pred| over valid
pixels at the five scales, averaged over the predicted keyframes.

PairNet (``method.network=pair``) has no state, so every keyframe of the run is predicted,
its measurement frames the best of the run's *other* keyframes (earlier or later) by the
same penalty. With ``sequence_length=2`` and ``n_measurement_frames=1`` this is the
original pairnet training (pairs, each frame predicted once from the other: "two-way").
``method.train.init`` may name a weights file of the other network: only the modules both
have are taken (:func:`~.weights.load_shared_modules`; the original went the other way,
initialising FusionNet from a trained pairnet).

Optionally (``method.train.cost_volume_loss`` > 0, our addition, not the original's) the
raw cost volume is supervised too: a softmax over its planes is pulled towards the plane
of the ground-truth inverse depth (cross-entropy with a two-hot target). WHY: trained from
scratch on two CPU cores, without ImageNet features, the network first learns the
scenes' mean depth and ignores the matching (its predictions barely follow the true
depth); a direct matching signal on the features makes the cost volume informative
from the first steps, and the encoder-decoder then has something to read.

Validation runs the online predictor (keyframe buffer, splatted previous depth) over
held-out scenes and scores it, and the plane-sweep baseline on the same keyframes
and measurement frames, with DeepVideoMVS's depth metrics.

Device: the loss runs where the network is (its batch tensors moved there, by the core or
here), and so does the validation's online predictor; the depth metrics are numpy on the CPU.
"""

from __future__ import annotations

import json
from pathlib import Path
from dataclasses import asdict
from typing import Any, Iterator, Mapping, Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from livepose.core.device import to_device
from livepose.core.training import TrainContext, TrainRecipe
from livepose.core.training.data import SceneCache, open_scenes, scene_configs
from livepose.core.training.metrics import depth_errors, mean_depth_errors

from .config import DeepVideoMVSTrainConfig
from .geometry import pose_distance
from .keyframes import measurement_penalty
from .model import FusionNet, FusionNetWidths, PairNet, build_network
from .predictor import DepthPredictor
from .weights import checkpoint_meta, load_shared_modules

__all__ = ["sample_keyframe_run", "make_batch_source", "fusionnet_loss", "pairnet_loss", "cost_volume_loss",
           "evaluate_depth", "FusionNetRecipe"]

#: the validation's name of each network's figures (``depth_metrics.json``)
SYSTEM_NAMES = {"fusion": "fusionnet", "pair": "pairnet"}


def sample_keyframe_run(scene: SceneCache, length: int, keyframe_distance: float, rng: np.random.Generator) -> Optional[list[int]]:
    """``length`` dataset indices walking forward from a random start, keyframe-spaced; None if the scene ends first."""
    valid = scene.valid_indices
    start = int(rng.integers(0, len(valid)))
    picked = [valid[start]]
    for idx in valid[start + 1:]:
        if pose_distance(scene.poses[picked[-1]], scene.poses[idx])[0] >= keyframe_distance:
            picked.append(idx)
            if len(picked) == length:
                return picked
    return None


def _measurements(poses: Sequence[np.ndarray], j: int, n: int, candidates: Optional[Sequence[int]] = None) -> list[int]:
    """Positions of the best ``n`` measurement keyframes for keyframe j (the buffer's penalty).

    ``candidates``: the positions to choose from; None = the earlier ones (< j), as the buffer.
    """
    cand = list(range(j)) if candidates is None else [int(i) for i in candidates]
    pen = []
    for i in cand:
        _, r, t = pose_distance(poses[j], poses[i])
        pen.append(measurement_penalty(r, t))
    n = min(n, len(cand))
    return [cand[int(i)] for i in np.argpartition(np.asarray(pen), n - 1)[:n]]


def _color_jitter(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    x = image.astype(np.float32) / 255.0
    x = np.clip(x * rng.uniform(0.8, 1.2) + rng.uniform(-0.1, 0.1), 0.0, 1.0) ** rng.uniform(0.8, 1.25)
    return (x * 255.0).astype(np.float32)


def make_batch_source(scenes: Sequence[SceneCache], tcfg: DeepVideoMVSTrainConfig, recurrent: bool = True):
    """``make_batches(split, rng)`` for the harness: every random choice comes from ``rng``.

    ``recurrent`` (FusionNet): keyframe j measures with earlier keyframes only; else (PairNet)
    with the best of all the other keyframes of its run.
    """
    batch_size, length, n_meas = tcfg.batch_size, tcfg.sequence_length, tcfg.n_measurement_frames
    kf_dist = tcfg.keyframe_pose_distance
    scale_range = tcfg.scale_augmentation or [1.0, 1.0]
    color = tcfg.color_augmentation
    detach = tcfg.detach_measurement_features
    cv_weight = tcfg.cost_volume_loss

    def make_batches(split: str, rng: np.random.Generator) -> Iterator[dict]:
        while True:
            images, depths, poses, ks = [], [], [], []
            while len(images) < batch_size:
                scene = scenes[int(rng.integers(0, len(scenes)))]
                run = sample_keyframe_run(scene, length, kf_dist, rng)
                if run is None:
                    continue
                frames = [scene.frame(i) for i in run]
                scale = float(np.exp(rng.uniform(np.log(scale_range[0]), np.log(scale_range[1]))))
                p = np.stack([f.pose for f in frames]).copy()
                p[:, :3, 3] = (p[:, :3, 3] - p[0, :3, 3]) * scale  # translation scaled with the depth
                images.append(np.stack([_color_jitter(f.image, rng) if color else f.image.astype(np.float32) for f in frames]))
                depths.append(np.stack([f.depth for f in frames]) * scale)
                poses.append(p)
                ks.append(frames[0].intrinsics)
            # measurement choice per sample (pose layouts differ); min(n, j) frames for keyframe j
            if recurrent:
                meas_per_sample = [[_measurements(list(p), j, n_meas) if j else [] for j in range(length)] for p in poses]
                n_per_keyframe = [min(n_meas, j) for j in range(length)]
            else:
                meas_per_sample = [[_measurements(list(p), j, n_meas, [i for i in range(length) if i != j])
                                    for j in range(length)] for p in poses]
                n_per_keyframe = [min(n_meas, length - 1)] * length
            yield {
                "images": torch.as_tensor(np.stack(images)).permute(0, 1, 4, 2, 3).contiguous(),  # (B, L, 3, h, w) 0..255
                "depths": torch.as_tensor(np.stack(depths), dtype=torch.float32),  # (B, L, h, w)
                "poses": torch.as_tensor(np.stack(poses), dtype=torch.float32),  # (B, L, 4, 4)
                "intrinsics": torch.as_tensor(np.stack(ks), dtype=torch.float32),  # (B, 3, 3)
                "measurements": meas_per_sample,
                "n_meas": n_per_keyframe,
                "detach_measurements": detach,
                "cost_volume_loss": cv_weight,
            }

    return make_batches


def _l1_inv(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """mean |1/gt - 1/pred| over pixels with gt > 0; gt nearest-resized to pred's size."""
    g = F.interpolate(gt[:, None], size=pred.shape[-2:], mode="nearest")[:, 0]
    valid = g > 0
    if not valid.any():
        return pred.sum() * 0.0
    return (1.0 / g[valid] - 1.0 / pred[valid]).abs().mean()


def cost_volume_loss(cost: torch.Tensor, gt: torch.Tensor, net: FusionNet | PairNet) -> torch.Tensor:
    """Cross-entropy of softmax-over-planes(cost) against the ground-truth plane.

    Args:
        cost: (B, D, h, w) mean feature dot products (higher = better match).
        gt: (B, H, W) depth in metres, 0 = invalid; nearest-resized to (h, w).
        net: gives the plane range (planes are uniform in inverse depth).

    The target is two-hot: the ground truth's fractional plane index in inverse depth,
    split linearly between its two neighbouring planes. Pixels outside the plane range
    or without depth are not scored.
    """
    w = net.widths
    g = F.interpolate(gt[:, None], size=cost.shape[-2:], mode="nearest")[:, 0]
    n = cost.shape[1]
    inv_step = (1.0 / w.min_depth - 1.0 / w.max_depth) / (n - 1)
    index = (1.0 / g.clamp(min=1e-6) - 1.0 / w.max_depth) / inv_step  # plane 0 = max_depth
    valid = (g > 0) & (index >= 0) & (index <= n - 1)
    if not valid.any():
        return cost.sum() * 0.0
    logp = F.log_softmax(cost, dim=1).permute(0, 2, 3, 1)[valid]  # (P, D)
    idx = index[valid]
    low = idx.floor().clamp(max=n - 2)
    frac = (idx - low)[:, None]
    low = low.long()[:, None]
    picked = logp.gather(1, low) * (1.0 - frac) + logp.gather(1, low + 1) * frac
    return -picked.mean()


def _run_features(net: FusionNet | PairNet, batch: Mapping[str, Any]):
    """(batch on the network's device, normalised (B, L, 3, H, W) images, per-level (B, L, ...) features)."""
    batch = to_device(batch, next(net.parameters()).device)
    images = net.normalise_image(batch["images"].flatten(0, 1)).unflatten(0, batch["images"].shape[:2])
    b, length = images.shape[:2]
    feats = net.features(images.flatten(0, 1))
    return batch, images, [f.unflatten(0, (b, length)) for f in feats]


def _measurement_inputs(batch: Mapping[str, Any], feats: list, j: int) -> tuple[list, list]:
    """Keyframe j's measurement frames, per sample of the batch: their half-resolution features and poses."""
    b, poses = feats[0].shape[0], batch["poses"]
    n = batch["n_meas"][j]
    meas_feats = [torch.stack([feats[0][s, batch["measurements"][s][j][m]] for s in range(b)]) for m in range(n)]
    if batch.get("detach_measurements", False):  # no gradient through the warp: ~2x cheaper backward
        meas_feats = [m.detach() for m in meas_feats]
    meas_poses = [torch.stack([poses[s, batch["measurements"][s][j][m]] for s in range(b)]) for m in range(n)]
    return meas_feats, meas_poses


def _add_keyframe_loss(sums: tuple, net: FusionNet | PairNet, preds: Sequence[torch.Tensor], gt: torch.Tensor,
                       extras: Mapping[str, torch.Tensor], cv_weight: float) -> tuple:
    """(total, full-resolution L1-inv, cost-volume term) sums with one predicted keyframe added."""
    total, full, cv_total = sums
    losses = [_l1_inv(p, gt) for p in preds]
    total = total + sum(losses)
    full = full + losses[0].detach()
    if cv_weight > 0:
        cv = cost_volume_loss(extras["cost_volume"], gt, net)
        total = total + cv_weight * cv
        cv_total = cv_total + cv.detach()
    return total, full, cv_total


def _mean_loss(sums: tuple, cv_weight: float, count: int) -> tuple[torch.Tensor, dict]:
    total, full, cv_total = sums
    figures = {"l1_inv_full": float(full) / count}
    if cv_weight > 0:
        figures["cost_volume_ce"] = float(cv_total) / count
    return total / count, figures


def fusionnet_loss(net: FusionNet, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict]:
    """Run the LSTM along each sampled keyframe run; the summed five-scale L1-inv, averaged over keyframes.

    The batch's tensors are moved to ``net``'s device first (nothing is copied when they are there).
    """
    batch, images, feats = _run_features(net, batch)
    length = images.shape[1]
    poses, k, depths = batch["poses"], batch["intrinsics"], batch["depths"]
    state, prev_pose = None, None
    cv_weight = float(batch.get("cost_volume_loss", 0.0))
    sums = (images.new_zeros(()), images.new_zeros(()), images.new_zeros(()))
    for j in range(1, length):
        meas_feats, meas_poses = _measurement_inputs(batch, feats, j)
        gt = depths[:, j]
        bottom_size = (images.shape[-2] // 32, images.shape[-1] // 32)
        estimate = F.interpolate(gt[:, None], size=bottom_size, mode="nearest") if prev_pose is not None else None
        extras: dict[str, torch.Tensor] = {}
        preds, state = net.step(
            images[:, j], poses[:, j], k, meas_feats, meas_poses, state=state, previous_pose=prev_pose,
            depth_estimate_bottom=estimate, ref_features=tuple(f[:, j] for f in feats),
            extras=extras if cv_weight > 0 else None,
        )
        prev_pose = poses[:, j]
        sums = _add_keyframe_loss(sums, net, preds, gt, extras, cv_weight)
    return _mean_loss(sums, cv_weight, length - 1)


def pairnet_loss(net: PairNet, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict]:
    """Every keyframe of each run predicted from its measurement frames (no state); the summed five-scale
    L1-inv (+ the cost-volume term), averaged over keyframes."""
    batch, images, feats = _run_features(net, batch)
    length = images.shape[1]
    poses, k, depths = batch["poses"], batch["intrinsics"], batch["depths"]
    cv_weight = float(batch.get("cost_volume_loss", 0.0))
    sums = (images.new_zeros(()), images.new_zeros(()), images.new_zeros(()))
    for j in range(length):
        meas_feats, meas_poses = _measurement_inputs(batch, feats, j)
        extras: dict[str, torch.Tensor] = {}
        preds, _ = net.step(images[:, j], poses[:, j], k, meas_feats, meas_poses,
                            ref_features=tuple(f[:, j] for f in feats), extras=extras if cv_weight > 0 else None)
        sums = _add_keyframe_loss(sums, net, preds, depths[:, j], extras, cv_weight)
    return _mean_loss(sums, cv_weight, length)


def evaluate_depth(net: FusionNet | PairNet, size: tuple[int, int], scenes: Sequence[SceneCache], n_meas: int = 2,
                   with_baseline: bool = True, keyframe_distance: float = 0.1) -> dict[str, Any]:
    """Online prediction over each scene's frames; DVMVS depth metrics per scene, network and baseline."""
    out: dict[str, Any] = {}
    for scene in scenes:
        predictor = DepthPredictor(net, size, n_meas, {"keyframe_pose_distance": keyframe_distance}, with_baseline=with_baseline)
        rows, base_rows = [], []
        for idx in scene.valid_indices:
            f = scene.frame(idx)
            _, pred = predictor.process(idx, f.image, f.intrinsics, f.pose)
            if pred is None:
                continue
            rows.append(depth_errors(pred.depth, f.depth))
            if with_baseline:
                base_rows.append(depth_errors(pred.baseline_depth, f.depth))
        out[scene.name] = {SYSTEM_NAMES[net.network]: mean_depth_errors(rows)}
        if with_baseline:
            out[scene.name]["plane_sweep"] = mean_depth_errors(base_rows)
    return out


def _flat(metrics: Mapping[str, Any], keys=("abs_rel", "abs_error", "rmse", "delta_125")) -> dict[str, float]:
    flat = {}
    for scene, systems in metrics.items():
        for system, figures in systems.items():
            for key in keys:
                flat[f"{scene}/{system}/{key}"] = figures[key]
    return flat


class FusionNetRecipe(TrainRecipe):
    """FusionNet's or PairNet's training (``method.network``): keyframe runs from the training scenes, the L1-inv
    loss (+ the cost-volume term), the online predictor scored on the validation scenes. Exported as float16
    (the shipped file's size halves)."""

    export_dtype = "float16"
    devices = ("cpu", "cuda")  # loss and validation compute on the network's device (fusionnet_loss, DepthPredictor)
    bn_recalibration_batches = 0  # optim.bn_recalibration_batches=50 trained the shipped network (docs/deepvideomvs.md)

    def setup(self, ctx: TrainContext) -> FusionNet | PairNet:
        tcfg: DeepVideoMVSTrainConfig = ctx.method.train
        self.tcfg = tcfg
        self.size = (int(tcfg.image_size[0]), int(tcfg.image_size[1]))
        network = ctx.method.network
        self.init_modules: list[str] = []
        if tcfg.init:
            net, self.init_modules = load_shared_modules(Path(tcfg.init), network, key="method.train.init")
        else:
            net = build_network(network, FusionNetWidths.from_mapping(tcfg.model, key="method.train.model"))
        data = ctx.data
        self.train_configs = scene_configs(data.get("train_scenes"))
        self.val_configs = scene_configs(data.get("val_scenes"))
        train_scenes = open_scenes(self.train_configs, self.size, int(data.get("stride") or 1), data.get("max_frames"))
        self.val_scenes = open_scenes(self.val_configs, self.size, 1, data.get("val_max_frames"))
        self.make_batches = make_batch_source(train_scenes, tcfg, recurrent=net.recurrent)
        self.last_eval: dict[str, Any] = {}
        self.net = net
        return net

    def batches(self, split: str, rng: np.random.Generator) -> Iterator[dict]:
        return self.make_batches(split, rng)

    def loss(self, model: FusionNet | PairNet, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict]:
        return fusionnet_loss(model, batch) if model.recurrent else pairnet_loss(model, batch)

    def validate(self, model: FusionNet | PairNet) -> Optional[dict[str, float]]:
        if not self.val_scenes:
            return None
        self.last_eval = evaluate_depth(model, self.size, self.val_scenes, self.tcfg.n_measurement_frames,
                                        with_baseline=True, keyframe_distance=self.tcfg.keyframe_pose_distance)
        return _flat(self.last_eval)

    def meta(self) -> dict[str, Any]:
        return {**checkpoint_meta(self.net, self.size), "train": asdict(self.tcfg), "init_modules": self.init_modules,
                "train_scenes": self.train_configs, "val_scenes": self.val_configs}

    def finish(self, model: FusionNet | PairNet, out_dir: Path) -> dict[str, Any]:
        (out_dir / "depth_metrics.json").write_text(json.dumps(self.last_eval, indent=2))
        return {"depth_metrics": self.last_eval}
