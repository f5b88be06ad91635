"""Atlas as a livepose method: F+ = Avg+(BackProj(E(B))), F- = Avg-(BackProj(E(B))).

The scene state holds

- the sparse feature SUM/COUNT volume (:class:`BlockFeatureVolume`), the linear part
  that de-integration inverts exactly;
- the per-keyframe fixed-point feature maps (``store=features``), so that F- subtracts
  exactly what F+ added without re-running the 2D network; ``store=images`` keeps
  nothing and recomputes them from the bundle's images (time for memory);
- the scene TSDF at the finest head, in blocks, re-predicted after each event only
  around the blocks whose features changed.

Devices: the 2D and 3D networks run on the device of ``net`` (``method.device``); what
they read is moved there and what they return comes back to the CPU at once. The integer
feature sums, the feature cache, the TSDF blocks and so the state stay on the CPU:
quantisation is exact in float64 on either side, integer sums are the same anywhere.
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Optional

import numpy as np
import torch
import torch.nn.functional as F

from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.interfaces import Bundle, Deintegrator, Frame, Integrator, Reconstruction
from livepose.plugins.atlas.config import REPREDICTION_MODES, STORE_MODES, check_volume_bounds
from livepose.plugins.atlas.model import AtlasNet
from livepose.plugins.atlas.volume import BlockFeatureVolume

FEATURE_STRIDE = 4


def preprocess(frame: Frame, image_size: tuple[int, int]) -> tuple[torch.Tensor, np.ndarray]:
    """Resize a frame's RGB image to ``image_size`` (w, h) and scale its intrinsics.

    Returns image (1, 3, h, w) float32 RGB 0..255 and K (3, 3) for the resized image.
    """
    img = np.asarray(frame.image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise DataFormatError(f"frame {frame.index} ({frame.name or 'unnamed'}): expected an (H, W, 3) RGB image, got shape {img.shape}")
    h0, w0 = img.shape[:2]
    w, h = image_size
    x = torch.from_numpy(np.array(img, dtype=np.float32)).permute(2, 0, 1)[None]
    if (h0, w0) != (h, w):
        x = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
    k = np.asarray(frame.intrinsics, dtype=np.float64).copy()
    if k.shape != (3, 3):
        raise DataFormatError(f"frame {frame.index}: expected (3, 3) intrinsics, got shape {k.shape}")
    k[0] *= w / w0
    k[1] *= h / h0
    return x, k


def feature_intrinsics(k_image: np.ndarray) -> np.ndarray:
    """K at stride-4 feature resolution (rows 0-1 divided by the stride, as Atlas does)."""
    k = np.asarray(k_image, dtype=np.float64).copy()
    k[:2] /= FEATURE_STRIDE
    return k


class AtlasReconstruction(Reconstruction):
    """The Atlas scene state (see the module docstring).

    Args:
        net: the network (eval mode); shared by every reconstruction of a run.
        store: ``features`` or ``images``.
        margin_blocks: how many blocks around a changed block are re-predicted (the
            receptive-field margin, in blocks of ``block_size`` voxels).
        context_blocks: extra blocks of input around the re-predicted region so that
            its border sees real neighbours rather than zero padding.
        block_size: voxels per block edge; a multiple of the net's divisor.
        reprediction: ``local`` (around the changed blocks) or ``full`` (every block,
            the original's whole-volume pass; slower, no margin error).
        max_depth: camera depth (metres) the rays are back-projected to; None = the
            network's ``max_depth`` (3 m).
        volume_bounds: ((x0, y0, z0), (x1, y1, z1)) world metres: back-project into this
            fixed box with no depth cap, as the original fills its fixed volume (rays
            stop at the box's walls instead of at ``max_depth``).
    """

    def __init__(
        self,
        net: AtlasNet,
        store: str = "features",
        margin_blocks: int = 1,
        context_blocks: int = 1,
        block_size: int = 8,
        frac_bits: int = 16,
        reprediction: str = "local",
        max_depth: Optional[float] = None,
        volume_bounds: Optional[Any] = None,
    ) -> None:
        if store not in STORE_MODES:
            raise ConfigError(f"method.store: expected one of {list(STORE_MODES)}, got {store!r}")
        if reprediction not in REPREDICTION_MODES:
            raise ConfigError(f"method.reprediction: expected one of {list(REPREDICTION_MODES)}, got {reprediction!r}")
        if max_depth is not None and not (isinstance(max_depth, (int, float)) and math.isfinite(max_depth) and max_depth > 0):
            raise ConfigError(f"method.max_depth: expected a positive depth in metres or null, got {max_depth!r}")
        self.reprediction = reprediction
        self.max_depth = float(max_depth) if max_depth is not None else float(net.cfg.max_depth)
        self.volume_bounds = _check_bounds(volume_bounds)
        if block_size % net.cfg.divisor:
            raise ConfigError(f"method.block_size: {block_size} is not a multiple of the 3D net's divisor {net.cfg.divisor}")
        if margin_blocks < 0 or context_blocks < 0:
            raise ConfigError("method.margin_blocks / method.context_blocks: expected non-negative block counts")
        self.net = net
        self.cfg = net.cfg
        self.device = next((p.device for p in net.parameters()), torch.device("cpu"))  # where the networks run
        self.store = store
        self.margin_blocks = int(margin_blocks)
        self.context_blocks = int(context_blocks)
        self.block_size = int(block_size)
        self.volume = BlockFeatureVolume(self.cfg.feature_channels, self.cfg.voxel_size, block_size, frac_bits)
        self.feature_cache: dict[int, torch.Tensor] = {}  # frame index -> (C, h, w) int64
        self.tsdf_blocks: dict[tuple[int, int, int], np.ndarray] = {}  # -> (b, b, b) float32
        self.last_predicted_blocks = 0

    # ------------------------------------------------------------------ features

    @torch.no_grad()
    def frame_features(self, frame: Frame) -> tuple[torch.Tensor, np.ndarray]:
        """Fixed-point feature map (C, h, w) int64 and feature-resolution K of a frame.

        With ``store=features`` the map is computed once and kept; ``store=images``
        recomputes it each time (deterministic on a given machine, thread count and
        device). The image is pre-processed on the CPU, the 2D network runs on
        ``self.device``, and the map is quantised on the CPU (the cache stays there).
        """
        image, k = preprocess(frame, self.cfg.image_size)
        cached = self.feature_cache.get(frame.index)
        if cached is None:
            feats = self.net.features2d(image.to(self.device))[0].cpu()
            cached = self.volume.quantize(feats)
            if self.store == "features":
                self.feature_cache[frame.index] = cached
        return cached, feature_intrinsics(k)

    def apply(self, bundle: Bundle, sign: int) -> None:
        """Avg+ (sign=+1) or Avg- (sign=-1) of every frame of ``bundle`` with its poses."""
        for frame, pose in zip(bundle.frames, bundle.poses):
            feats, k_feat = self.frame_features(frame)
            depth, bounds = self._ray_reach(pose)
            if depth > 0:
                self.volume.add_frame(feats, k_feat, pose, depth, sign=sign, bounds=bounds)

    def _ray_reach(self, pose: np.ndarray) -> tuple[float, Optional[tuple[np.ndarray, np.ndarray]]]:
        """How far a frame's rays go: ``max_depth``, or with ``volume_bounds`` up to the
        farthest corner of the box (camera depth) and clipped to it (voxel indices)."""
        if self.volume_bounds is None:
            return self.max_depth, None
        lo, hi = self.volume_bounds
        corners = np.array([[lo[0] if a else hi[0], lo[1] if b else hi[1], lo[2] if c else hi[2]]
                            for a in (0, 1) for b in (0, 1) for c in (0, 1)])
        world_to_cam = np.linalg.inv(np.asarray(pose, dtype=np.float64))
        z = corners @ world_to_cam[2, :3] + world_to_cam[2, 3]
        vs = self.cfg.voxel_size
        box = (np.ceil(lo / vs - 1e-9).astype(np.int64), np.floor(hi / vs + 1e-9).astype(np.int64))
        return float(z.max()), box

    # ------------------------------------------------------------------ prediction

    def _dilate(self, keys: set[tuple[int, int, int]], r: int) -> set[tuple[int, int, int]]:
        if r == 0 or not keys:
            return set(keys)
        arr = np.array(sorted(keys), dtype=np.int64)
        offs = np.stack(np.meshgrid(*[np.arange(-r, r + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
        out = (arr[:, None, :] + offs[None]).reshape(-1, 3)
        return {tuple(int(v) for v in row) for row in np.unique(out, axis=0)}

    @torch.no_grad()
    def predict_dirty(self) -> int:
        """Re-predict the TSDF of the blocks within ``margin_blocks`` of a changed block
        and merge it into the scene TSDF. Returns how many blocks were written."""
        dirty = self.volume.dirty
        if not dirty:
            return 0
        if self.reprediction == "full":
            write = set(self.volume.blocks())
            region = set(self.tsdf_blocks) | write
        else:
            region = self._dilate(dirty, self.margin_blocks)
            write = {k for k in region if self.volume.has_block(k)}
        for key in region - write:
            self.tsdf_blocks.pop(key, None)  # emptied by a de-integration
        self.volume.dirty = set()
        self.last_predicted_blocks = len(write)
        if not write:
            return 0
        arr = np.array(sorted(write), dtype=np.int64)
        lo = arr.min(axis=0) - self.context_blocks
        hi = arr.max(axis=0) + self.context_blocks
        dims = hi - lo + 1
        mean, counts = self.volume.dense(lo, dims)
        tsdf = self._predict_tsdf(mean)
        tsdf = torch.where(counts > 0, tsdf, torch.ones_like(tsdf)).numpy()
        b = self.block_size
        for key in write:
            r = [key[d] - int(lo[d]) for d in range(3)]
            self.tsdf_blocks[key] = tsdf[r[0] * b : (r[0] + 1) * b, r[1] * b : (r[1] + 1) * b, r[2] * b : (r[2] + 1) * b].copy()
        return len(write)

    @torch.no_grad()
    def predict_full(self) -> np.ndarray:
        """Predict over the whole allocated region at once (what the original does at
        each readout); returns the dense TSDF (X, Y, Z) with block origin ``self.block_bounds()[0]``."""
        lo, dims = self.block_bounds()
        mean, counts = self.volume.dense(lo, dims)
        tsdf = self._predict_tsdf(mean)
        return torch.where(counts > 0, tsdf, torch.ones_like(tsdf)).numpy()

    def _predict_tsdf(self, mean: torch.Tensor) -> torch.Tensor:
        """Finest-head TSDF (X, Y, Z) float32 on the CPU of a mean feature box (C, X, Y, Z) (CPU),
        the 3D network run on ``self.device``."""
        return self.net.forward3d(mean[None].to(self.device))[-1][0, 0].cpu()

    def block_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        keys = self.volume.blocks()
        if not keys:
            return np.zeros(3, dtype=np.int64), np.ones(3, dtype=np.int64)
        arr = np.array(keys, dtype=np.int64)
        lo = arr.min(axis=0) - self.context_blocks
        return lo, arr.max(axis=0) + self.context_blocks - lo + 1

    # ------------------------------------------------------------------ readout

    def dense_tsdf(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Scene TSDF as a dense array over its blocks' bounding box (+1 block of padding).

        Returns tsdf (X, Y, Z) float32 (1 where unobserved), observed (X, Y, Z) bool and
        the world position (3,) of voxel (0, 0, 0).
        """
        self.predict_dirty()
        b = self.block_size
        if not self.tsdf_blocks:
            return np.ones((1, 1, 1), np.float32), np.zeros((1, 1, 1), bool), np.zeros(3)
        arr = np.array(sorted(self.tsdf_blocks), dtype=np.int64)
        lo = arr.min(axis=0) - 1
        dims = (arr.max(axis=0) + 1 - lo + 1) * b
        tsdf = np.ones(tuple(dims), np.float32)
        observed = np.zeros(tuple(dims), bool)
        for key, block in self.tsdf_blocks.items():
            r = (np.array(key) - lo) * b
            sl = tuple(slice(int(r[d]), int(r[d]) + b) for d in range(3))
            tsdf[sl] = block
            counts = self.volume.voxel_counts(key)
            if counts is not None:
                observed[sl] = counts.numpy() > 0
        return tsdf, observed, lo * b * self.cfg.voxel_size

    def extract_mesh(self):
        import trimesh
        from skimage.measure import marching_cubes

        tsdf, observed, origin = self.dense_tsdf()
        if not observed.any() or tsdf.min() > 0 or tsdf.max() < 0:
            return trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), dtype=np.int64))
        try:
            verts, faces, _, _ = marching_cubes(tsdf, level=0.0, mask=observed)
        except (ValueError, RuntimeError):
            return trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), dtype=np.int64))
        verts = verts * self.cfg.voxel_size + origin
        # skimage orients faces for "inside = greater"; ours is inside = negative.
        return trimesh.Trimesh(vertices=verts, faces=faces[:, ::-1].copy(), process=False)

    # ------------------------------------------------------------------ state

    def state_dict(self) -> dict[str, Any]:
        return {
            "volume": self.volume.state_dict(),
            "dirty": sorted(self.volume.dirty),
            "feature_cache": {int(k): v.clone() for k, v in self.feature_cache.items()},
            "tsdf_blocks": {k: v.copy() for k, v in self.tsdf_blocks.items()},
            "store": self.store,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        for name in ("volume", "feature_cache", "tsdf_blocks"):
            if name not in state:
                raise DataFormatError(f"atlas reconstruction state: missing field {name!r}")
        self.volume.load_state_dict(state["volume"])
        self.volume.dirty = {tuple(k) for k in state.get("dirty", [])}
        self.feature_cache = {int(k): torch.as_tensor(v).cpu() for k, v in state["feature_cache"].items()}
        self.tsdf_blocks = {tuple(k): np.asarray(v, np.float32) for k, v in state["tsdf_blocks"].items()}

    def memory_bytes(self) -> int:
        cache = sum(v.numel() * v.element_size() for v in self.feature_cache.values())
        tsdf = sum(v.nbytes for v in self.tsdf_blocks.values())
        return int(self.volume.memory_bytes() + cache + tsdf)


def _check_bounds(value: Any) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """``volume_bounds`` as (lo (3,), hi (3,)) float64 metres, or None (checked by ``config.check_volume_bounds``)."""
    box = check_volume_bounds(value)
    return None if box is None else (np.array(box[0], np.float64), np.array(box[1], np.float64))


class AtlasIntegrator(Integrator):
    """F+: Avg+ of the bundle's back-projected features, then a local TSDF re-prediction."""

    def integrate(self, reconstruction: Reconstruction, bundle: Bundle) -> None:
        if not isinstance(reconstruction, AtlasReconstruction):
            raise TypeError(f"atlas integrator needs an AtlasReconstruction, got {type(reconstruction).__name__}")
        reconstruction.apply(bundle, +1)
        reconstruction.predict_dirty()


class AtlasDeintegrator(Deintegrator):
    """F-: Avg- with the stale poses (exact inverse of F+).

    The TSDF re-prediction is deferred to the next integration or readout, so an update
    event (F- then F+) runs the 3D network once over the union of the changed blocks.
    """

    def deintegrate(self, reconstruction: Reconstruction, bundle: Bundle) -> None:
        if not isinstance(reconstruction, AtlasReconstruction):
            raise TypeError(f"atlas deintegrator needs an AtlasReconstruction, got {type(reconstruction).__name__}")
        reconstruction.apply(bundle, -1)
