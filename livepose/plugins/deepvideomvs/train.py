"""Training FusionNet with the shared harness (``livepose train method=deepvideomvs``).

A sample is a short run of keyframes from one training scene, chosen as the keyframe
buffer would (combined pose distance from the previous keyframe); keyframe j > 0 takes
its measurement frames from the earlier ones by the original's penalty. The ConvLSTM
runs along the run, its hidden state warped with the ground-truth depth at 1/32 (as
the original trains). Loss: the original's "L1-inv", mean |1/gt - 1/pred| over valid
pixels at the five scales, averaged over the predicted keyframes.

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
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterator, Mapping, Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from livepose.core.config import get, to_plain
from livepose.core.errors import ConfigError
from livepose.core.training import fit, training_out_dir
from livepose.core.training.data import SceneCache, open_scenes, scene_configs
from livepose.core.training.metrics import depth_errors, mean_depth_errors

from .geometry import pose_distance
from .keyframes import measurement_penalty
from .model import FusionNet, FusionNetWidths
from .predictor import DepthPredictor
from .weights import load_checkpoint, save_checkpoint

__all__ = ["sample_keyframe_run", "make_batch_source", "fusionnet_loss", "cost_volume_loss", "evaluate_depth", "train"]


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


def _measurements(poses: Sequence[np.ndarray], j: int, n: int) -> list[int]:
    """Positions (< j) of the best ``n`` measurement keyframes for keyframe j (the buffer's penalty)."""
    pen = []
    for i in range(j):
        _, r, t = pose_distance(poses[j], poses[i])
        pen.append(measurement_penalty(r, t))
    n = min(n, j)
    return [int(i) for i in np.argpartition(np.asarray(pen), n - 1)[:n]]


def _color_jitter(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    x = image.astype(np.float32) / 255.0
    x = np.clip(x * rng.uniform(0.8, 1.2) + rng.uniform(-0.1, 0.1), 0.0, 1.0) ** rng.uniform(0.8, 1.25)
    return (x * 255.0).astype(np.float32)


def make_batch_source(scenes: Sequence[SceneCache], tcfg: Mapping[str, Any]):
    """``make_batches(split, rng)`` for :func:`fit`: every random choice comes from ``rng``."""
    batch_size = int(tcfg.get("batch_size", 2))
    length = int(tcfg.get("sequence_length", 4))
    n_meas = int(tcfg.get("n_measurement_frames", 2))
    kf_dist = float(tcfg.get("keyframe_pose_distance", 0.1))
    scale_range = tcfg.get("scale_augmentation") or [1.0, 1.0]
    color = bool(tcfg.get("color_augmentation", True))
    detach = bool(tcfg.get("detach_measurement_features", True))
    cv_weight = float(tcfg.get("cost_volume_loss", 0.0) or 0.0)
    if cv_weight < 0:
        raise ConfigError(f"method.train.cost_volume_loss must be >= 0, got {cv_weight}")
    if length < 2:
        raise ConfigError(f"method.train.sequence_length must be >= 2, got {length}")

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
            meas_per_sample = [[_measurements(list(p), j, n_meas) if j else [] for j in range(length)] for p in poses]
            yield {
                "images": torch.as_tensor(np.stack(images)).permute(0, 1, 4, 2, 3).contiguous(),  # (B, L, 3, h, w) 0..255
                "depths": torch.as_tensor(np.stack(depths), dtype=torch.float32),  # (B, L, h, w)
                "poses": torch.as_tensor(np.stack(poses), dtype=torch.float32),  # (B, L, 4, 4)
                "intrinsics": torch.as_tensor(np.stack(ks), dtype=torch.float32),  # (B, 3, 3)
                "measurements": meas_per_sample,
                "n_meas": [min(n_meas, j) for j in range(length)],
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


def cost_volume_loss(cost: torch.Tensor, gt: torch.Tensor, net: FusionNet) -> torch.Tensor:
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


def fusionnet_loss(net: FusionNet, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict]:
    """Run the LSTM along each sampled keyframe run; the summed five-scale L1-inv, averaged over keyframes."""
    images = net.normalise_image(batch["images"].flatten(0, 1)).unflatten(0, batch["images"].shape[:2])
    b, length = images.shape[:2]
    feats = net.features(images.flatten(0, 1))
    feats = [f.unflatten(0, (b, length)) for f in feats]
    poses, k, depths = batch["poses"], batch["intrinsics"], batch["depths"]
    state, prev_pose = None, None
    total = images.new_zeros(())
    full = images.new_zeros(())
    cv_weight = float(batch.get("cost_volume_loss", 0.0))
    cv_total = images.new_zeros(())
    for j in range(1, length):
        n = batch["n_meas"][j]
        meas_feats = [torch.stack([feats[0][s, batch["measurements"][s][j][m]] for s in range(b)]) for m in range(n)]
        if batch.get("detach_measurements", False):  # no gradient through the warp: ~2x cheaper backward
            meas_feats = [m.detach() for m in meas_feats]
        meas_poses = [torch.stack([poses[s, batch["measurements"][s][j][m]] for s in range(b)]) for m in range(n)]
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
        losses = [_l1_inv(p, gt) for p in preds]
        total = total + sum(losses)
        full = full + losses[0].detach()
        if cv_weight > 0:
            cv = cost_volume_loss(extras["cost_volume"], gt, net)
            total = total + cv_weight * cv
            cv_total = cv_total + cv.detach()
    figures = {"l1_inv_full": float(full) / (length - 1)}
    if cv_weight > 0:
        figures["cost_volume_ce"] = float(cv_total) / (length - 1)
    return total / (length - 1), figures


def evaluate_depth(net: FusionNet, size: tuple[int, int], scenes: Sequence[SceneCache], n_meas: int = 2,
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
        out[scene.name] = {"fusionnet": mean_depth_errors(rows)}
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


def train(cfg: Any) -> dict[str, Any]:
    """``MethodSpec.train``: the whole composed ``train`` config -> final figures."""
    mcfg = cfg.method
    tcfg = to_plain(get(mcfg, "train", None)) or {}
    size = tuple(int(s) for s in tcfg.get("image_size", [128, 160]))
    if len(size) != 2 or any(s % 32 or s <= 0 for s in size):
        raise ConfigError(f"method.train.image_size: expected [height, width], multiples of 32, got {list(size)}")
    init = tcfg.get("init")
    if init:
        net, _ = load_checkpoint(Path(str(init)))
    else:
        net = FusionNet(FusionNetWidths.from_mapping(tcfg.get("model") or {}))
    data = cfg.data
    stride = int(get(data, "stride", 1) or 1)
    train_scenes = open_scenes(scene_configs(get(data, "train_scenes")), size, stride, get(data, "max_frames", None))
    val_scenes = open_scenes(scene_configs(get(data, "val_scenes")), size, 1, get(data, "val_max_frames", None))
    n_meas = int(tcfg.get("n_measurement_frames", 2))
    kf = float(tcfg.get("keyframe_pose_distance", 0.1))
    out_dir = training_out_dir(cfg, "deepvideomvs")
    last_eval: dict[str, Any] = {}

    def validate(model: FusionNet) -> dict[str, float]:
        last_eval.clear()
        last_eval.update(evaluate_depth(model, size, val_scenes, n_meas, with_baseline=True, keyframe_distance=kf))
        return _flat(last_eval)

    meta = {"widths": net.widths.as_dict(), "image_size": list(size), "train": tcfg,
            "train_scenes": scene_configs(get(data, "train_scenes")), "val_scenes": scene_configs(get(data, "val_scenes"))}
    result = fit(net, make_batch_source(train_scenes, tcfg), fusionnet_loss, to_plain(cfg.optim) | {"seed": int(cfg.seed)},
                 out_dir, validate=validate if val_scenes else None, meta=meta, resume=bool(get(cfg, "resume", True)))
    (out_dir / "depth_metrics.json").write_text(json.dumps(last_eval, indent=2))
    export = get(cfg, "export", None)
    if export:  # float16, to keep the shipped file small
        Path(str(export)).parent.mkdir(parents=True, exist_ok=True)
        figures = {"depth_metrics": last_eval, "steps": result.steps, "final_loss": result.final_loss}
        save_checkpoint(net, Path(str(export)), size, meta={**meta, **figures}, half=True)
    return {"steps": result.steps, "final_loss": result.final_loss, "seconds": round(result.seconds, 1),
            "weights": str(result.weights), "exported_to": str(export) if export else None, "depth_metrics": last_eval}
