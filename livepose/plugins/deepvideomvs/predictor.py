"""The online per-keyframe pipeline of FusionNet or PairNet (the original's ``run-testing-online``).

For each offered frame: keyframe decision (buffer of 30); for a new keyframe, the best
measurement frames from the buffer, the averaged cost volume, encoder, (FusionNet only)
the ConvLSTM whose hidden state is warped by the previous prediction splatted into this
view, and the decoder. PairNet keeps no state: nothing is warped, kept or reset between
keyframes, so a keyframe's depth depends on it and its measurement frames alone. Features
of buffered keyframes are cached (they depend on the image only), so each keyframe's
backbone runs once.

The network's device (``method.device``) is where every tensor of this module lives:
images, poses and intrinsics go there as they enter, the cached features and the LSTM
state stay there, and a prediction comes back to the CPU as numpy (the depth store, the
TSDF and the keyframe buffer's poses are numpy on the CPU).

Poses are 4x4 camera-to-world (metres, OpenCV axes).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np
import torch

from livepose.core.datasets.base import intrinsics_for_size
from livepose.core.datasets.io import resize_rgb

from .baseline import plane_sweep_depth
from .keyframes import KeyframeBuffer, KeyframeDecision
from .model import FusionNet, PairNet

__all__ = ["BufferedKeyframe", "Prediction", "DepthPredictor", "prepare_image"]


def prepare_image(image: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Resize an RGB uint8 (H, W, 3) image to ``size`` = (h, w); return it and the scaled (3, 3) K."""
    src = image.shape[:2]
    return resize_rgb(np.ascontiguousarray(image), size), intrinsics_for_size(np.asarray(intrinsics, dtype=np.float64), src, size)


@dataclass
class BufferedKeyframe:
    """What the keyframe buffer keeps per keyframe (its pose is kept by the buffer)."""

    index: int
    image: np.ndarray  # (h, w, 3) uint8 at network size
    features_half: torch.Tensor  # (1, f, h/2, w/2)

    def nbytes(self) -> int:
        return int(self.image.nbytes + self.features_half.numel() * self.features_half.element_size())


@dataclass
class Prediction:
    """The depth of one keyframe at network size, and what produced it."""

    index: int
    depth: np.ndarray  # (h, w) float32 metres
    intrinsics: np.ndarray  # (3, 3) at (h, w)
    image: np.ndarray  # (h, w, 3) uint8
    measurement_indices: list[int] = field(default_factory=list)
    baseline_depth: Optional[np.ndarray] = None


def _t(x: np.ndarray, device: torch.device) -> torch.Tensor:
    """(1, ...) float32 tensor of ``x`` on ``device`` (a pose or intrinsics entering the network)."""
    return torch.as_tensor(np.asarray(x, dtype=np.float32), device=device)[None]


def _numpy(x: torch.Tensor) -> np.ndarray:
    """``x`` as float32 numpy on the CPU, where a prediction meets the depth store and the TSDF."""
    return x.detach().cpu().numpy().astype(np.float32)


class DepthPredictor:
    """FusionNet (with its recurrent state) or PairNet (without) over a stream of (image, K, pose) frames.

    Args:
        net: the network (put in eval mode here); its device is the predictor's.
        image_size: (h, w) network input, multiples of 32.
        n_measurement_frames: measurement frames per keyframe (2).
        buffer: keyword arguments of :class:`KeyframeBuffer`.
        with_baseline: also compute the plane-sweep baseline depth (for evaluation).
    """

    def __init__(self, net: FusionNet | PairNet, image_size: tuple[int, int], n_measurement_frames: int = 2,
                 buffer: Optional[dict[str, Any]] = None, with_baseline: bool = False) -> None:
        h, w = int(image_size[0]), int(image_size[1])
        if h % 32 or w % 32 or h <= 0 or w <= 0:
            raise ValueError(f"FusionNet input size must be positive multiples of 32, got {h}x{w} (h x w)")
        self.net = net.eval()
        self.device = next((p.device for p in net.parameters()), torch.device("cpu"))
        self.size = (h, w)
        self.n_measurement_frames = int(n_measurement_frames)
        self.buffer: KeyframeBuffer[BufferedKeyframe] = KeyframeBuffer(**(buffer or {}))
        self.with_baseline = with_baseline
        self.tracking_lost_resets = 0
        self.reset()

    def reset(self) -> None:
        """Forget the recurrent state (after lost tracking, or a new sequence)."""
        self.state: Optional[tuple[torch.Tensor, torch.Tensor]] = None
        self.previous_depth: Optional[torch.Tensor] = None
        self.previous_pose: Optional[torch.Tensor] = None

    def update_pose(self, index: int, pose: np.ndarray) -> None:
        """A buffered keyframe's pose was corrected: later cost volumes must use the new pose."""
        for entry in self.buffer.buffer:
            if entry.item is not None and entry.item.index == index:
                entry.pose = np.asarray(pose, dtype=np.float64).copy()

    def memory_bytes(self) -> int:
        """Bytes of the buffer (images + cached features) and the recurrent state."""
        total = sum(e.item.nbytes() for e in self.buffer.buffer)
        for t in ([*self.state] if self.state else []) + [self.previous_depth]:
            if t is not None:
                total += t.numel() * t.element_size()
        return int(total)

    def _normalised(self, image: np.ndarray) -> torch.Tensor:
        """(1, 3, h, w) ImageNet-normalised on the network's device, from an (h, w, 3) uint8 image."""
        return self.net.normalise_image(torch.from_numpy(np.array(image))[None].to(self.device))

    @torch.no_grad()
    def features_half(self, image: np.ndarray) -> torch.Tensor:
        return self.net.features(self._normalised(image))[0]

    def offer_lost(self, n_frames: int) -> bool:
        """Offer ``n_frames`` frames with a lost pose, as the original's loop would one by one.

        Why: livepose hands the method keyframes only, and a lost frame never becomes one;
        the scheduler counts the lost frames before each keyframe instead
        (``Bundle.meta["lost_frames_before"]``). Returns whether tracking counted as
        lost (buffer cleared, recurrent state reset).
        """
        lost = False
        for _ in range(int(n_frames)):
            if self.buffer.try_new_keyframe(np.full((4, 4), np.nan), None) == KeyframeDecision.TRACKING_LOST:  # type: ignore[arg-type]
                self.reset()
                self.tracking_lost_resets += 1
                lost = True
        return lost

    @torch.no_grad()
    def process(self, index: int, image: np.ndarray, intrinsics: np.ndarray, pose: np.ndarray) -> tuple[KeyframeDecision, Optional[Prediction]]:
        """Offer one frame (any size; resized here). Returns the decision and, for NEW, the prediction."""
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            decision = self.buffer.try_new_keyframe(pose, None)  # type: ignore[arg-type]
            if decision == KeyframeDecision.TRACKING_LOST:
                self.reset()
                self.tracking_lost_resets += 1
            return decision, None
        small, k = prepare_image(image, intrinsics, self.size)
        norm = self._normalised(small)
        feats = self.net.features(norm)
        decision = self.buffer.try_new_keyframe(pose, BufferedKeyframe(int(index), small, feats[0]))
        if decision != KeyframeDecision.NEW:
            return decision, None
        measurements = self.buffer.best_measurement_frames(self.n_measurement_frames)
        pose_t, k_t = _t(pose, self.device), _t(k, self.device)
        meas_feats = [m.features_half for _, m in measurements]
        meas_poses = [_t(p, self.device) for p, _ in measurements]
        if self.net.recurrent:
            depths, self.state = self.net.step(
                norm, pose_t, k_t, meas_feats, meas_poses,
                state=self.state, previous_pose=self.previous_pose, previous_depth=self.previous_depth, ref_features=feats,
            )
            self.previous_depth = depths[0][:, None]
            self.previous_pose = pose_t
        else:  # PairNet: no state to carry
            depths, _ = self.net.step(norm, pose_t, k_t, meas_feats, meas_poses, ref_features=feats)
        pred = Prediction(int(index), _numpy(depths[0][0]), k, small, [m.index for _, m in measurements])
        if self.with_baseline:
            pred.baseline_depth = _numpy(plane_sweep_depth(
                norm, [self._normalised(m.image) for _, m in measurements],
                pose_t, [_t(p, self.device) for p, _ in measurements], k_t, self.net.planes.tolist(),
            )[0])
        return decision, pred

    @torch.no_grad()
    def predict_once(self, image: np.ndarray, intrinsics: np.ndarray, pose: np.ndarray,
                     measurements: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
        """Depth of one view from (image, K, pose) measurement triples, without recurrent state.

        Used to recompute a keyframe's depth after a pose update. Returns (depth, K) at network size.
        """
        small, k = prepare_image(image, intrinsics, self.size)
        norm = self._normalised(small)
        feats = self.net.features(norm)
        meas_feats = [self.features_half(prepare_image(im, kk, self.size)[0]) for im, kk, _ in measurements]
        depths, _ = self.net.step(norm, _t(pose, self.device), _t(k, self.device), meas_feats,
                                  [_t(p, self.device) for _, _, p in measurements], ref_features=feats)
        return _numpy(depths[0][0]), k
