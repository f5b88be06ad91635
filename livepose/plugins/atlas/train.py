"""``livepose train method=atlas``: train a (reduced) Atlas on scenes with depth.

Ground truth follows the original's recipe (METHODS.md 3.1) with livepose's engine: one
:class:`~livepose.core.tsdf.TSDFVolume` per head voxel size (trunc 3 voxels, max depth
3 m) fused from the scene's depth maps. The engine only allocates voxels near the
surface, so free space is added as the original has it: a voxel seen in front of the
measured depth (by more than the truncation) is a known +1.

A sample is a random set of frames from a window of the sequence, back-projected into a
random block-aligned crop of the scene grid, exactly as inference back-projects (same
pre-processing, same nearest-pixel rule), but with float sums so gradients reach the
2D network. :class:`AtlasRecipe` hands these to the core's runner
(:func:`livepose.core.training.run_recipe`), which owns the loop and everything around it.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping, Optional, Sequence

import numpy as np
import torch

from livepose.core.errors import ConfigError
from livepose.core.training.recipe import TrainContext, TrainRecipe
from livepose.core.validation import node_from_config
from livepose.plugins.atlas.config import AtlasMethodConfig, AtlasTrainConfig
from livepose.plugins.atlas.model import REDUCED_MODEL, AtlasConfig, AtlasNet, tsdf_loss
from livepose.plugins.atlas.reconstruction import feature_intrinsics, preprocess
from livepose.plugins.atlas.volume import backproject_frame

#: Target of voxels no depth map observed (neither near a surface nor seen free). The
#: original initialises its GT to +1 in its sign (positive = behind the surface) and its
#: loss trains whole unobserved z-columns (outside the room) to that value; in livepose's
#: sign (positive = in front) the same value is -1. Using +1 here (as before) taught the
#: fine head "free" behind every wall, a thin negative shell between two positive regions.
UNOBSERVED_TSDF = -1.0


@dataclass
class SceneData:
    """One training scene: pre-processed images, poses and the dense GT grids.

    ``origin`` is the fine voxel index of grid voxel (0, 0, 0) (a multiple of the
    block size); ``tsdf[s]``/``observed[s]`` are (X_s, Y_s, Z_s) for head ``s``
    (coarse to fine), X_s = X / 2**(n_scales - 1 - s).
    """

    name: str
    images: torch.Tensor  # (N, 3, h, w) float32 RGB 0..255 at cfg.image_size
    k_feat: np.ndarray  # (3, 3) at feature resolution (shared by all frames)
    poses: np.ndarray  # (N, 4, 4) camera-to-world
    origin: np.ndarray  # (3,) int64
    tsdf: list[torch.Tensor]
    observed: list[torch.Tensor]


def _seen_free(dims, origin_world, voxel, depths, k_depth, poses, trunc, max_depth) -> np.ndarray:
    """Voxels that some depth map sees in front of its surface by more than ``trunc``."""
    axes = [np.arange(d) for d in dims]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).astype(np.float64) * voxel + origin_world
    free = np.zeros(grid.shape[0], bool)
    h, w = depths.shape[1:]
    for depth, pose in zip(depths, poses):
        w2c = np.linalg.inv(pose)
        cam = grid @ w2c[:3, :3].T + w2c[:3, 3]
        z = cam[:, 2]
        ok = z > 1e-6
        px = np.full(z.shape, -1, np.int64)
        py = np.full(z.shape, -1, np.int64)
        px[ok] = np.floor(k_depth[0, 0] * cam[ok, 0] / z[ok] + k_depth[0, 2] + 0.5).astype(np.int64)
        py[ok] = np.floor(k_depth[1, 1] * cam[ok, 1] / z[ok] + k_depth[1, 2] + 0.5).astype(np.int64)
        ok &= (px >= 0) & (px < w) & (py >= 0) & (py < h)
        d = np.zeros(z.shape, np.float32)
        d[ok] = depth[py[ok], px[ok]]
        free |= ok & (d > 0) & (z < d - trunc) & (z <= max_depth)
    return free.reshape(dims)


def head_grid_shift(head_voxel: float, fine_voxel: float) -> float:
    """World offset (m, same on x, y, z) of a head's GT voxel centres from ``I * head_voxel``.

    The heads are sparsified and masked coarse to fine by nearest upsampling (fine voxel
    j takes coarse cell ``j // f``, f = head_voxel / fine_voxel), so coarse cell I stands
    for fine voxels f*I .. f*I + f - 1, whose centres average to
    ``(f*I + (f - 1) / 2) * fine_voxel``. Its target must be the TSDF there; fused at
    ``I * head_voxel`` (the engine's centre) it sits (f - 1) / 2 fine voxels off (12 cm
    for the 32 cm head of the reduced model), and a coarse +1 then wipes out real surface.
    """
    factor = int(round(head_voxel / fine_voxel))
    return 0.5 * (factor - 1) * fine_voxel


def prepare_scene(dataset: Any, cfg: AtlasConfig, frame_stride: int, gt_stride: int, block_size: int = 8,
                  max_frames: Optional[int] = None) -> SceneData:
    """Read a dataset once: images at ``cfg.image_size`` and GT grids at every head scale."""
    from livepose.core.tsdf import TSDFVolume

    indices = list(range(0, len(dataset), max(1, frame_stride)))
    if max_frames:
        indices = indices[: int(max_frames)]
    images, poses, depths = [], [], []
    k_img = None
    for i in indices:
        frame = dataset.frame(i)
        if frame.depth is None or frame.gt_pose is None or not np.all(np.isfinite(frame.gt_pose)):
            continue
        img, k_img = preprocess(frame, cfg.image_size)
        images.append(img[0])
        poses.append(np.asarray(frame.gt_pose, np.float64))
        depths.append(np.asarray(frame.depth, np.float32))
        k_depth = np.asarray(frame.intrinsics, np.float64)
    if len(images) < 2:
        raise ConfigError(f"training scene {getattr(dataset, 'scene', dataset)}: needs >= 2 frames with depth and pose")
    poses_arr = np.stack(poses)
    depth_arr = np.stack(depths)
    gt_idx = list(range(0, len(images), max(1, gt_stride)))
    head_sizes = cfg.head_voxel_sizes()
    fine = cfg.voxel_size
    vols, shifts = [], []
    for vs in head_sizes:
        shift = head_grid_shift(vs, fine)
        vol = TSDFVolume(voxel_size=vs, trunc_voxels=3.0, max_depth=cfg.max_depth, block_size=8)
        for j in gt_idx:
            # the engine puts voxel I at I * vs; fusing with the world moved by -shift puts
            # it at I * vs + shift, the centroid of the fine voxels the head cell covers
            shifted = poses_arr[j].copy()
            shifted[:3, 3] -= shift
            vol.integrate(depth_arr[j], k_depth, shifted)
        vols.append(vol)
        shifts.append(shift)
    ijk_f, _, _ = vols[-1].voxels()
    lo = np.floor_divide(ijk_f.min(axis=0), block_size) * block_size - block_size
    hi = (np.floor_divide(ijk_f.max(axis=0), block_size) + 2) * block_size
    dims_fine = hi - lo
    tsdfs, observed = [], []
    for s, (vs, vol, shift) in enumerate(zip(head_sizes, vols, shifts)):
        factor = int(round(vs / fine))
        dims = dims_fine // factor
        origin_s = lo // factor
        # unobserved = UNOBSERVED_TSDF (-1, "behind a surface"): the original's unobserved
        # is +1 in ITS sign, which is behind; the z-column rule of the loss trains it there
        t = np.full(tuple(dims), UNOBSERVED_TSDF, np.float32)
        o = _seen_free(tuple(dims), origin_s * vs + shift, vs, depth_arr[gt_idx], k_depth, poses_arr[gt_idx], vol.trunc, cfg.max_depth)
        t[o] = 1.0  # seen in front of the surface: known free space
        ijk, tsdf, _ = vol.voxels()
        rel = ijk - origin_s
        inside = np.all((rel >= 0) & (rel < dims), axis=1)
        rel, tsdf = rel[inside], tsdf[inside]
        t[rel[:, 0], rel[:, 1], rel[:, 2]] = tsdf
        o[rel[:, 0], rel[:, 1], rel[:, 2]] = True
        tsdfs.append(torch.from_numpy(t))
        observed.append(torch.from_numpy(o))
    name = f"{getattr(dataset, 'name', 'scene')}:{getattr(dataset, 'scene', '?')}"
    return SceneData(name, torch.stack(images), feature_intrinsics(k_img), poses_arr, lo.astype(np.int64), tsdfs, observed)


def backproject_dense(
    net: AtlasNet, images: torch.Tensor, k_feat: np.ndarray, poses: np.ndarray, crop_lo: np.ndarray, crop_dims: Sequence[int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Differentiable Atlas back-projection of a few frames into a dense crop.

    images (N, 3, h, w) on the network's device; crop_lo (3,) fine voxel index of the
    crop's voxel (0, 0, 0). Which voxel sees which pixel is computed on the CPU in float64
    (:func:`backproject_frame`, the same rule as inference) and the indices are moved to
    the network's device; the sums are float32 there even under autocast (``optim.amp``:
    the 2D net's fp16 / bf16 features are summed in float32).
    Returns the mean features (C, X, Y, Z) float32 and the counts (X, Y, Z), on that device.
    """
    cfg = net.cfg
    feats = net.features2d(images)  # (N, C, h/4, w/4)
    n, c, h, w = feats.shape
    device = feats.device
    dims = [int(v) for v in crop_dims]
    total = dims[0] * dims[1] * dims[2]
    sums = torch.zeros((c, total), dtype=torch.float32, device=device)
    counts = torch.zeros(total, dtype=torch.float32, device=device)
    for i in range(n):
        lo = np.asarray(crop_lo, dtype=np.int64)
        ijk, pix = backproject_frame((h, w), k_feat, poses[i], cfg.voxel_size, cfg.max_depth, (lo, lo + np.array(dims) - 1))
        rel = ijk - torch.as_tensor(lo)
        lin = ((rel[:, 0] * dims[1] + rel[:, 1]) * dims[2] + rel[:, 2]).to(device)
        sums = sums.index_add(1, lin, feats[i].reshape(c, h * w)[:, pix.to(device)].to(torch.float32))
        counts.index_add_(0, lin, torch.ones_like(lin, dtype=torch.float32))
    mean = sums / counts.clamp(min=1)
    return mean.view(c, *dims), counts.view(*dims)


def sample_batches(scenes: Sequence[SceneData], train: AtlasTrainConfig, voxel_size: float, rng: np.random.Generator,
                   block: int = 8) -> Iterator[dict]:
    """Endless random samples: scene, frame set, block-aligned crop (all from ``rng``).

    ``train`` gives the crop, the window, the frames per sample and the loss options;
    ``voxel_size`` is the network's finest voxel (metres).
    """
    crop = np.array(train.crop, dtype=np.int64)
    while True:
        scene = scenes[int(rng.integers(len(scenes)))]
        n = scene.images.shape[0]
        window = min(train.window, n)
        start = int(rng.integers(0, n - window + 1))
        k = min(train.frames_per_sample, window)
        idx = np.sort(rng.choice(np.arange(start, start + window), size=k, replace=False))
        dims = np.array(scene.tsdf[-1].shape)
        crop_dims = np.minimum(crop, dims)
        # centre the crop near the cameras' look-at points, jittered by whole blocks
        look = scene.poses[idx, :3, 3] + scene.poses[idx, :3, 2] * 1.5
        centre = np.round(look.mean(axis=0) / voxel_size).astype(np.int64) - scene.origin
        lo = centre - crop_dims // 2 + rng.integers(-1, 2, 3) * block
        lo = np.clip((lo // block) * block, 0, dims - crop_dims)
        color = None
        if train.color_augmentation:  # per frame: gain, bias, gamma (exposure / white-balance-like)
            color = (rng.uniform(0.75, 1.25, (k, 3)), rng.uniform(-0.08, 0.08, (k, 1)), rng.uniform(0.8, 1.25, (k, 1)))
        yield {"scene": scene, "frames": idx, "lo": lo, "dims": crop_dims, "color": color,
               "balance": train.balance, "mask_unseen": train.mask_unseen}


def jitter_colors(images: torch.Tensor, color: Optional[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> torch.Tensor:
    """(N, 3, h, w) RGB 0..255 with per-frame channel gain (N, 3), bias (N, 1) and gamma (N, 1) applied."""
    if color is None:
        return images
    gain, bias, gamma = (torch.as_tensor(c, dtype=images.dtype, device=images.device)[:, :, None, None] for c in color)
    x = (images / 255.0 * gain + bias).clamp(0.0, 1.0) ** gamma
    return x * 255.0


def sample_loss(net: AtlasNet, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
    """Atlas loss of one sample (see :func:`livepose.plugins.atlas.model.tsdf_loss`).

    The batch holds a :class:`SceneData` (CPU tensors) and numpy indices, which the core
    does not move: the sample's images and GT crops are moved to the network's device here.
    """
    device = next(net.parameters()).device
    scene: SceneData = batch["scene"]
    idx, lo, dims = batch["frames"], batch["lo"], batch["dims"]
    images = jitter_colors(scene.images[idx].to(device), batch.get("color"))
    mean, counts = backproject_dense(net, images, scene.k_feat, scene.poses[idx], scene.origin + lo, dims)
    preds = net.forward3d(mean[None])
    targets, masks, valid = [], [], []
    n_scales = len(preds)
    seen = (counts > 0).float()[None, None]
    for s in range(n_scales):
        f = 2 ** (n_scales - 1 - s)
        sl = tuple(slice(int(lo[d]) // f, (int(lo[d]) + int(dims[d])) // f) for d in range(3))
        targets.append(scene.tsdf[s][sl][None, None].to(device))
        masks.append(scene.observed[s][sl][None, None].to(device))
        valid.append(torch.nn.functional.max_pool3d(seen, f) > 0 if f > 1 else seen > 0)
    loss, per_scale = tsdf_loss(preds, targets, masks, balance=bool(batch.get("balance", False)),
                                valid=valid if batch.get("mask_unseen", False) else None)
    return loss, {f"loss_s{s}": v for s, v in enumerate(per_scale)}


class AtlasRecipe(TrainRecipe):
    """``livepose train method=atlas``: what only Atlas knows about its training.

    The core (:func:`livepose.core.training.run_recipe`) owns the run folder, the seed,
    threads, resume, BatchNorm recalibration (none by default: Atlas never needed it) and
    the exported file (float32, as shipped). The network is built first in :meth:`setup`,
    right after the core seeds torch, so its initial weights follow ``seed`` alone.
    """

    export_dtype = "float32"
    bn_recalibration_batches = 0
    #: ``livepose train device=cuda``: the networks, the differentiable back-projection's sums
    #: and the loss run on the model's device; the GT grids and the voxel/pixel indices are built
    #: on the CPU and moved per sample (:func:`sample_loss`)
    devices = ("cpu", "cuda")
    ignored_data_keys = {"cache_mb": "every scene's images and dense ground truth are prepared once and kept "
                                     "(docs/training_at_scale.md)"}

    def setup(self, ctx: TrainContext) -> AtlasNet:
        method = ctx.method
        if not isinstance(method, AtlasMethodConfig):  # a composed node (a caller other than livepose train)
            method = node_from_config(AtlasMethodConfig, method, "method", label="method=atlas")
        self.train_cfg = method.train
        self.model_cfg = AtlasConfig.from_mapping(method.model or REDUCED_MODEL)
        net = AtlasNet(self.model_cfg)
        if self.train_cfg.init:
            from livepose.plugins.atlas.method import load_network

            init_net, _ = load_network(self.train_cfg.init, self.model_cfg.to_dict())
            net.load_state_dict(init_net.state_dict())
        t0 = time.monotonic()
        stride = int(ctx.data.get("stride", 1) or 1)
        self.scenes = self._load(ctx.data.get("train_scenes"), ctx.data.get("max_frames"), stride)
        if not self.scenes:
            raise ConfigError("data.train_scenes: no training scenes given")
        self.val_scenes = self._load(ctx.data.get("val_scenes"), ctx.data.get("val_max_frames"), stride)
        self.prep_seconds = time.monotonic() - t0
        return net

    def _load(self, configs: Any, max_frames: Optional[int], stride: int) -> list[SceneData]:
        from livepose.core.datasets import open_dataset
        from livepose.core.training.data import scene_configs

        return [prepare_scene(open_dataset(dict(c)), self.model_cfg, stride, self.train_cfg.gt_stride, max_frames=max_frames)
                for c in scene_configs(configs)]

    def batches(self, split: str, rng: np.random.Generator) -> Iterator[dict]:
        return sample_batches(self.scenes, self.train_cfg, self.model_cfg.voxel_size, rng)

    def loss(self, model: AtlasNet, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        return sample_loss(model, batch)

    def validate(self, model: AtlasNet) -> dict[str, float]:
        """Mean loss over ``val_samples`` fixed (seed 12345), unjittered samples of each validation scene."""
        plain = dataclasses.replace(self.train_cfg, color_augmentation=False)
        out: dict[str, float] = {}
        for scene in self.val_scenes:
            gen = sample_batches([scene], plain, self.model_cfg.voxel_size, np.random.default_rng(12345))
            losses = [float(sample_loss(model, next(gen))[0]) for _ in range(plain.val_samples)]
            out[f"val_loss[{scene.name}]"] = float(np.mean(losses))
        return out

    def meta(self) -> dict[str, Any]:
        """``model`` rebuilds the network (``method.load_network``); the rest records the run."""
        return {"model": self.model_cfg.to_dict(), "train": dataclasses.asdict(self.train_cfg),
                "prep_seconds": self.prep_seconds,
                "train_scenes": [s.name for s in self.scenes], "val_scenes": [s.name for s in self.val_scenes]}

    def finish(self, model: AtlasNet, out_dir: Path) -> dict[str, Any]:
        return {"prep_seconds": round(self.prep_seconds, 1)}
