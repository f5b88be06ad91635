"""DeepVideoMVS in livepose: per-keyframe learned depth fused into the core TSDF.

F+ (new bundle): each keyframe goes through the DVMVS keyframe buffer; a keyframe the
buffer accepts gets its depth from FusionNet (measurement frames from the buffer), and
the depth is stored and fused into the TSDF with the bundle's pose. F- (update): the
stored depths are fused with negative weight at the stale poses, which the TSDF engine
inverts exactly; re-integration fuses them again at the new poses. Depth is computed
once per keyframe (the paper's relaxed policy) unless ``recompute_depth_on_update`` is
set, which re-runs the network with the new poses before re-integration (without
recurrent state: the sequence it came from is gone).

Optional multi-view consistency filter (``depth_filter_rel``, our addition): before a new
depth is stored, pixels that agree with none of the previous ``depth_filter_views``
predicted depths (within the relative tolerance, at the poses of the time) are dropped.
WHY: a network that commits to its matches is wrong in places by far more than a voxel,
and each such pixel puts a floating surface into the TSDF; what is stored is what is
fused and de-fused, so de-integration stays exact. Off by default: with the newly trained
networks it cost more completeness than it gained accuracy (docs/deepvideomvs.md).

The depth store is shared by every reconstruction the parts make, so ``from_scratch``
rebuilds also reuse the depths instead of running the network again.
FusionNet runs on ``method.device`` (``device=cuda`` moves it); the depth store, the TSDF
and the keyframe poses stay on the CPU as numpy, each depth coming back as it is predicted.
Poses are 4x4 camera-to-world (metres, OpenCV axes).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Optional

import numpy as np
import torch

from livepose.core.device import resolve_device
from livepose.core.errors import ConfigError
from livepose.core.interfaces import Bundle, Deintegrator, Integrator, MethodParts, Reconstruction
from livepose.core.tsdf import TSDFVolume

from .config import DeepVideoMVSConfig, check_image_size
from .geometry import consistent_views
from .keyframes import KeyframeDecision
from .model import FusionNet, FusionNetWidths, PairNet, build_network
from .predictor import DepthPredictor, prepare_image
from .weights import default_weights, load_checkpoint, load_official_weights

__all__ = ["StoredDepth", "DepthStore", "DVMVSReconstruction", "DVMVSIntegrator", "DVMVSDeintegrator", "build", "load_network"]


@dataclass
class StoredDepth:
    """A keyframe's predicted depth and what is needed to fuse it again."""

    depth: Optional[np.ndarray]  # (h, w) float32 metres; None: the buffer gave no depth (first / too close)
    intrinsics: np.ndarray  # (3, 3) at (h, w)
    image: Optional[np.ndarray]  # (h, w, 3) uint8 (colour, and recomputation)
    measurement_indices: list[int]
    decision: int

    def nbytes(self) -> int:
        n = self.intrinsics.nbytes
        n += 0 if self.depth is None else self.depth.nbytes
        n += 0 if self.image is None else self.image.nbytes
        return int(n)


class DepthStore:
    """Per-keyframe depths (by frame index), the online predictor, and the latest poses."""

    def __init__(self, predictor: DepthPredictor, recompute_on_update: bool, keep_images: bool,
                 filter_rel: float = 0.0, filter_views: int = 2, measurement_poses: str = "arrival") -> None:
        self.predictor = predictor
        self.measurement_poses = measurement_poses
        self.recompute_on_update = recompute_on_update
        self.keep_images = keep_images
        self.filter_rel = float(filter_rel)
        self.filter_views = int(filter_views)
        self.recent: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # unfiltered (depth, K, pose), newest last
        self.filtered_fraction: list[float] = []
        self.depths: dict[int, StoredDepth] = {}
        self.latest_pose: dict[int, np.ndarray] = {}
        self.source_frames: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # index -> (image, K) for recomputation
        self.predict_seconds = 0.0
        self.predictions = 0

    def stats(self) -> dict:
        """Depth work of the run, for metrics.json's ``method_stats``."""
        ff = self.filtered_fraction
        return {"depth_predictions": self.predictions, "depth_predict_s": round(self.predict_seconds, 3),
                "tracking_lost_resets": self.predictor.tracking_lost_resets,
                "depth_filtered_fraction_mean": float(np.mean(ff)) if ff else None,
                "depth_filtered_maps": len(ff)}

    def nbytes(self) -> int:
        total = sum(s.nbytes() for s in self.depths.values())
        total += sum(d.nbytes for d, _, _ in self.recent)
        total += sum(im.nbytes + k.nbytes for im, k in self.source_frames.values())
        return int(total + self.predictor.memory_bytes())

    def depth_for(self, frame, pose: np.ndarray, lost_before: int = 0) -> StoredDepth:
        """The stored depth of ``frame``; predicted now when the frame is new, or recomputed on update.

        ``lost_before``: frames with a lost pose in a row just before this (new) frame,
        offered to the keyframe buffer first so that its tracking-lost reset fires.
        """
        index = int(frame.index)
        stored = self.depths.get(index)
        if stored is None:
            t0 = time.perf_counter()
            if lost_before:
                self.predictor.offer_lost(lost_before)
            decision, pred = self.predictor.process(index, frame.image, frame.intrinsics, pose)
            self.predict_seconds += time.perf_counter() - t0
            if pred is not None:
                self.predictions += 1
                stored = StoredDepth(self._filtered(pred.depth, pred.intrinsics, pose), pred.intrinsics, pred.image,
                                     pred.measurement_indices, int(decision))
            else:
                _, k = prepare_image(frame.image, frame.intrinsics, self.predictor.size)
                stored = StoredDepth(None, k, None, [], int(decision))
            if self.keep_images:
                self.source_frames[index] = (np.array(frame.image), np.asarray(frame.intrinsics, dtype=np.float64))
            self.depths[index] = stored
            return self._remember(index, pose, stored)
        if self.measurement_poses == "latest":
            self.predictor.update_pose(index, pose)
        if self.recompute_on_update and stored.depth is not None and stored.measurement_indices:
            meas = []
            for m in stored.measurement_indices:
                if m in self.source_frames and m in self.latest_pose:
                    im, k = self.source_frames[m]
                    meas.append((im, k, self.latest_pose[m]))
            if meas:
                t0 = time.perf_counter()
                depth, k = self.predictor.predict_once(frame.image, frame.intrinsics, pose, meas)
                self.predict_seconds += time.perf_counter() - t0
                self.predictions += 1
                stored.depth, stored.intrinsics = depth, k
        return self._remember(index, pose, stored)

    def _filtered(self, depth: np.ndarray, intrinsics: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """``depth`` with the pixels no recent prediction agrees with set to 0 (when the filter is on).

        The first prediction (nothing to compare with) is kept whole.
        """
        if self.filter_rel <= 0:
            return depth
        out = depth
        if self.recent:
            agree = consistent_views(depth, intrinsics, pose, self.recent, self.filter_rel)
            out = np.where(agree >= 1, depth, 0.0).astype(np.float32)
            self.filtered_fraction.append(float(1.0 - (out > 0).sum() / max(int((depth > 0).sum()), 1)))
        self.recent = (self.recent + [(depth, np.asarray(intrinsics, np.float64), np.asarray(pose, np.float64).copy())])[-self.filter_views:]
        return out

    def _remember(self, index: int, pose: np.ndarray, stored: StoredDepth) -> StoredDepth:
        self.latest_pose[index] = np.asarray(pose, dtype=np.float64).copy()
        return stored


class DVMVSReconstruction(Reconstruction):
    """The scene state: a TSDF volume, plus (shared) the per-keyframe depth store.

    ``state_dict`` holds numpy only (the LSTM state is copied off the network's device), so a
    session saved on a GPU resumes on a CPU; ``load_state_dict`` puts it on the predictor's device.
    """

    def __init__(self, volume: TSDFVolume, store: DepthStore) -> None:
        self.volume = volume
        self.store = store

    def extract_mesh(self):
        return self.volume.extract_mesh()

    def memory_bytes(self) -> int:
        """TSDF bytes + stored per-keyframe depths (+ images) + the network's keyframe buffer and state."""
        return int(self.volume.memory_bytes() + self.store.nbytes())

    def state_dict(self) -> dict[str, Any]:
        depths = {
            int(i): {"depth": s.depth, "intrinsics": s.intrinsics, "image": s.image,
                     "measurement_indices": list(s.measurement_indices), "decision": s.decision}
            for i, s in self.store.depths.items()
        }
        p = self.store.predictor
        buffer = [{"pose": e.pose, "index": e.item.index, "image": e.item.image} for e in p.buffer.buffer]
        recurrent = None
        if p.state is not None:
            recurrent = {"hidden": _cpu_numpy(p.state[0]), "cell": _cpu_numpy(p.state[1]),
                         "previous_depth": _cpu_numpy(p.previous_depth), "previous_pose": _cpu_numpy(p.previous_pose)}
        return {"volume": self.volume.state_dict(), "depths": depths,
                "latest_pose": {int(k): v for k, v in self.store.latest_pose.items()},
                "source_frames": {int(k): v for k, v in self.store.source_frames.items()},
                "buffer": buffer, "lost_counter": p.buffer.lost_counter, "recurrent": recurrent,
                "filter_recent": [{"depth": d, "intrinsics": k, "pose": q} for d, k, q in self.store.recent]}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        from .predictor import BufferedKeyframe

        self.volume.load_state_dict(state["volume"], source="deepvideomvs state 'volume'")
        s = self.store
        s.depths = {int(i): StoredDepth(d["depth"], d["intrinsics"], d["image"], list(d["measurement_indices"]), int(d["decision"]))
                    for i, d in state["depths"].items()}
        s.latest_pose = {int(k): np.asarray(v) for k, v in state["latest_pose"].items()}
        s.source_frames = {int(k): tuple(v) for k, v in state.get("source_frames", {}).items()}
        s.recent = [(np.asarray(r["depth"]), np.asarray(r["intrinsics"]), np.asarray(r["pose"])) for r in state.get("filter_recent", [])]
        p = s.predictor
        p.buffer.clear()
        for e in state["buffer"]:
            p.buffer.buffer.append(_entry(e, p, BufferedKeyframe))
        p.buffer.lost_counter = int(state.get("lost_counter", 0))
        p.reset()
        rec = state.get("recurrent")
        if rec is not None:
            p.state = (_on(rec["hidden"], p.device), _on(rec["cell"], p.device))
            p.previous_depth = _on(rec["previous_depth"], p.device)
            p.previous_pose = _on(rec["previous_pose"], p.device)


def _cpu_numpy(x: Optional[torch.Tensor]) -> Optional[np.ndarray]:
    """A recurrent tensor as numpy on the CPU (a session saved on a GPU loads on a CPU); None stays None."""
    return None if x is None else x.detach().cpu().numpy()


def _on(x: Any, device: torch.device) -> Optional[torch.Tensor]:
    """A saved recurrent array back as a tensor on the predictor's device; None stays None."""
    return None if x is None else torch.as_tensor(x, device=device)


def _entry(e: Mapping[str, Any], predictor: DepthPredictor, cls):
    from .keyframes import _Entry

    image = np.asarray(e["image"])
    return _Entry(np.asarray(e["pose"], dtype=np.float64), cls(int(e["index"]), image, predictor.features_half(image)))


class DVMVSIntegrator(Integrator):
    """F+: predict (once) and fuse each keyframe's depth at its pose."""

    def __init__(self, color: bool = True, weight: float = 1.0) -> None:
        self.color = color
        self.weight = weight

    def integrate(self, reconstruction: Reconstruction, bundle: Bundle) -> None:
        rec: DVMVSReconstruction = reconstruction  # type: ignore[assignment]
        lost = dict(bundle.meta.get("lost_frames_before") or {})
        for frame, pose in zip(bundle.frames, bundle.poses):
            stored = rec.store.depth_for(frame, pose, lost_before=int(lost.get(int(frame.index), 0)))
            if stored.depth is not None:
                rec.volume.integrate(stored.depth, stored.intrinsics, pose, weight=self.weight,
                                     color=stored.image if self.color else None)


class DVMVSDeintegrator(Deintegrator):
    """F-: fuse the stored depths at the stale poses with negative weight (exact inverse)."""

    def __init__(self, color: bool = True, weight: float = 1.0) -> None:
        self.color = color
        self.weight = weight

    def deintegrate(self, reconstruction: Reconstruction, bundle: Bundle) -> None:
        rec: DVMVSReconstruction = reconstruction  # type: ignore[assignment]
        for frame, pose in zip(bundle.frames, bundle.poses):
            stored = rec.store.depths.get(int(frame.index))
            if stored is None:
                raise ConfigError(f"deepvideomvs: frame {frame.index} of bundle {bundle.bundle_id} was never integrated")
            if stored.depth is not None:
                rec.volume.deintegrate(stored.depth, stored.intrinsics, pose, weight=self.weight,
                                       color=stored.image if self.color else None)


def load_network(cfg: DeepVideoMVSConfig) -> tuple[FusionNet | PairNet, tuple[int, int], str]:
    """The network (``method.network``) the method config asks for, its input (h, w), and where its weights came from.

    ``weights_dir`` (the official files) wins over ``weights`` (a livepose weights file;
    null = the shipped one of ``method.network``). Weights of the other network are an
    error naming the field.
    """
    if cfg.weights_dir:
        net = build_network(cfg.network, FusionNetWidths.from_mapping(cfg.model))
        load_official_weights(net, Path(cfg.weights_dir))
        size = cfg.image_size or (256, 320)
        source = f"official weights {cfg.weights_dir}"
    else:
        path = Path(cfg.weights or default_weights(cfg.network))
        net, meta = load_checkpoint(path, "method.weights", network=cfg.network)
        size = cfg.image_size or meta.get("image_size", (256, 320))
        source = str(path)
    return net.eval(), check_image_size(size, "method.image_size"), source


def build(cfg: DeepVideoMVSConfig) -> MethodParts:
    """Build the deepvideomvs parts from the checked method config."""
    device = resolve_device(cfg.device, "method.device")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    net, size, source = load_network(cfg)
    net = net.to(device)  # the predictor computes where its network is
    buffer = {"buffer_size": cfg.buffer_size, "keyframe_pose_distance": cfg.keyframe_pose_distance,
              "optimal_t": cfg.optimal_t, "optimal_r": cfg.optimal_r, "lost_limit": cfg.lost_limit}
    store = DepthStore(DepthPredictor(net, size, cfg.n_measurement_frames, buffer),
                       recompute_on_update=cfg.recompute_depth_on_update, keep_images=cfg.recompute_depth_on_update,
                       filter_rel=cfg.depth_filter_rel, filter_views=cfg.depth_filter_views,
                       measurement_poses=cfg.measurement_poses)

    def new_reconstruction() -> DVMVSReconstruction:
        return DVMVSReconstruction(
            TSDFVolume(voxel_size=cfg.voxel_size, trunc_voxels=cfg.trunc_voxels, max_depth=cfg.max_depth,
                       color=cfg.color, carve_free_space=cfg.carve_free_space), store
        )

    return MethodParts(
        new_reconstruction=new_reconstruction,
        integrator=DVMVSIntegrator(color=cfg.color, weight=cfg.weight),
        deintegrator=DVMVSDeintegrator(color=cfg.color, weight=cfg.weight),
        info={"integration": "linear (TSDF)", "network": net.network, "weights": source, "image_size": list(size),
              "widths": net.widths.as_dict(), "n_measurement_frames": cfg.n_measurement_frames,
              "recompute_depth_on_update": cfg.recompute_depth_on_update, "voxel_size": cfg.voxel_size,
              "max_depth": cfg.max_depth, "depth_filter_rel": cfg.depth_filter_rel,
              "depth_filter_views": cfg.depth_filter_views, "carve_free_space": cfg.carve_free_space,
              "measurement_poses": cfg.measurement_poses, "device": str(device)},
        stats=store.stats,
    )
