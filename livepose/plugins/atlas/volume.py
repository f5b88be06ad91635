"""Sparse, exactly invertible accumulation of back-projected 2D features (Avg+ / Avg-).

Atlas keeps a dense running SUM of features and a COUNT per voxel and divides only when
the 3D network reads them. livepose keeps the same two quantities in blocks of
``block_size**3`` voxels that are allocated when a frustum first touches them, so a
room-sized scene stays small, and freed again when a de-integration empties them.

Exactness: a de-integration must restore the sums bit for bit, whatever happened in
between. Floating-point sums are order dependent, so features are quantised to fixed
point (``round(f * 2**frac_bits)``) and summed as int64; integer addition is
associative, so ``+x`` then ``-x`` cancels exactly in any order. With the default 16
fractional bits the quantisation step is 1.5e-5, far below the network's noise.

Geometry: voxel ``ijk`` has its centre at ``ijk * voxel_size`` in world metres (grid
anchored at the world origin, as the original's ``coord * voxel_size + origin``).
"""

from __future__ import annotations

from typing import Any, Iterable, Mapping, Optional

import numpy as np
import torch

from livepose.core.errors import DataFormatError
from livepose.core.nn.sparse import unique_coords

__all__ = ["BlockFeatureVolume", "backproject_frame", "frustum_voxels"]


def frustum_voxels(
    intrinsics: np.ndarray,
    pose: np.ndarray,
    width: int,
    height: int,
    voxel_size: float,
    max_depth: float,
    bounds: Optional[tuple[np.ndarray, np.ndarray]] = None,
) -> torch.Tensor:
    """Integer voxel coords (M, 3) int64 of the axis-aligned box around a camera frustum.

    intrinsics: (3, 3) for a ``width`` x ``height`` image; pose: (4, 4) camera-to-world
    (metres, OpenCV axes). The box spans the camera centre and the four far corners at
    ``max_depth``; :func:`backproject_frame` tests every voxel in it. ``bounds`` =
    (lo, hi) inclusive voxel indices clips the box (a training crop).
    """
    k_inv = np.linalg.inv(np.asarray(intrinsics, dtype=np.float64))
    corners = np.array([[0, 0, 1], [width, 0, 1], [0, height, 1], [width, height, 1]], dtype=np.float64)
    rays = corners @ k_inv.T
    pts_cam = np.concatenate([np.zeros((1, 3)), rays / rays[:, 2:3] * max_depth], axis=0)
    pose = np.asarray(pose, dtype=np.float64)
    pts = pts_cam @ pose[:3, :3].T + pose[:3, 3]
    lo = np.floor(pts.min(axis=0) / voxel_size).astype(np.int64) - 1
    hi = np.ceil(pts.max(axis=0) / voxel_size).astype(np.int64) + 1
    if bounds is not None:
        lo = np.maximum(lo, np.asarray(bounds[0], dtype=np.int64))
        hi = np.minimum(hi, np.asarray(bounds[1], dtype=np.int64))
        if np.any(hi < lo):
            return torch.zeros((0, 3), dtype=torch.int64)
    axes = [torch.arange(int(a), int(b) + 1, dtype=torch.int64) for a, b in zip(lo, hi)]
    grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)
    return grid.reshape(-1, 3)


def backproject_frame(
    features_shape: tuple[int, int],
    intrinsics_feat: np.ndarray,
    pose: np.ndarray,
    voxel_size: float,
    max_depth: float,
    bounds: Optional[tuple[np.ndarray, np.ndarray]] = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Which voxels see which feature pixel (Atlas's nearest-pixel back-projection).

    Args:
        features_shape: (h, w) of the feature map.
        intrinsics_feat: (3, 3) intrinsics at feature resolution (image K with rows 0-1
            divided by the stride).
        pose: (4, 4) camera-to-world, metres, OpenCV axes.
    Returns:
        ijk (M, 3) int64 voxel coords and pix (M,) int64 flat pixel index ``py * w + px``
        of every voxel whose centre projects inside the map at depth (0, max_depth].
        The computation is float64 and deterministic, so the same pose reproduces the same
        voxel set bit for bit (what de-integration relies on).
    """
    h, w = features_shape
    ijk = frustum_voxels(intrinsics_feat, pose, w, h, voxel_size, max_depth, bounds)
    pose = torch.as_tensor(np.asarray(pose, dtype=np.float64))
    k = torch.as_tensor(np.asarray(intrinsics_feat, dtype=np.float64))
    world_to_cam = torch.linalg.inv(pose)
    proj = k @ world_to_cam[:3, :]  # (3, 4)
    world = ijk.to(torch.float64) * voxel_size
    cam = world @ proj[:, :3].T + proj[:, 3]
    z = cam[:, 2]
    safe_z = torch.where(z > 0, z, torch.ones_like(z))
    px = torch.round(cam[:, 0] / safe_z)
    py = torch.round(cam[:, 1] / safe_z)
    # max_depth compares the camera-frame depth, not the homogeneous z of K @ X.
    depth = (world @ world_to_cam[:3, :3].T + world_to_cam[:3, 3])[:, 2]
    valid = (z > 0) & (depth <= max_depth) & (px >= 0) & (px < w) & (py >= 0) & (py < h)
    pix = (py[valid] * w + px[valid]).to(torch.int64)
    return ijk[valid], pix


class BlockFeatureVolume:
    """Running feature SUM (int64 fixed point) and COUNT (int32) in sparse voxel blocks.

    Args:
        channels: feature channels C.
        voxel_size: voxel edge in metres.
        block_size: voxels per block edge (8: a block is one cell of the 3D net's
            coarsest level, so block-aligned crops always have valid dims).
        frac_bits: fixed-point fractional bits of the stored sums.
    """

    def __init__(self, channels: int, voxel_size: float, block_size: int = 8, frac_bits: int = 16) -> None:
        self.channels = int(channels)
        self.voxel_size = float(voxel_size)
        self.block_size = int(block_size)
        self.frac_bits = int(frac_bits)
        self.scale = float(2**self.frac_bits)
        self._slots: dict[tuple[int, int, int], int] = {}
        self._free: list[int] = []
        n = self.block_size**3
        self.sums = torch.zeros((0, n, self.channels), dtype=torch.int64)
        self.counts = torch.zeros((0, n), dtype=torch.int32)
        self.dirty: set[tuple[int, int, int]] = set()

    # ------------------------------------------------------------------ basics

    @property
    def n_blocks(self) -> int:
        return len(self._slots)

    def blocks(self) -> list[tuple[int, int, int]]:
        return sorted(self._slots)

    def has_block(self, key: tuple[int, int, int]) -> bool:
        return key in self._slots

    def memory_bytes(self) -> int:
        return int(self.sums.numel() * 8 + self.counts.numel() * 4)

    def quantize(self, features: torch.Tensor) -> torch.Tensor:
        """Float features -> int64 fixed point (deterministic rounding)."""
        return torch.round(features.to(torch.float64) * self.scale).to(torch.int64)

    def _grow(self, needed: int) -> None:
        cap = self.sums.shape[0]
        if needed <= cap:
            return
        new_cap = max(needed, 2 * cap, 16)
        n = self.block_size**3
        sums = torch.zeros((new_cap, n, self.channels), dtype=torch.int64)
        counts = torch.zeros((new_cap, n), dtype=torch.int32)
        sums[:cap] = self.sums
        counts[:cap] = self.counts
        self.sums, self.counts = sums, counts
        self._free.extend(range(new_cap - 1, cap - 1, -1))

    def _slot_for(self, key: tuple[int, int, int], create: bool) -> int:
        slot = self._slots.get(key)
        if slot is None:
            if not create:
                raise ValueError(
                    f"de-integration touches voxel block {key}, which holds no features: the bundle "
                    "was not integrated with these poses (or was removed already)"
                )
            if not self._free:
                self._grow(self.sums.shape[0] + 1)
            slot = self._free.pop()
            self._slots[key] = slot
        return slot

    # ------------------------------------------------------------------ Avg+ / Avg-

    def accumulate(self, ijk: torch.Tensor, values: torch.Tensor, sign: int) -> None:
        """Add (sign=+1) or subtract (sign=-1) per-voxel fixed-point features.

        ijk: (M, 3) int64 voxel coords, each at most once; values: (M, C) int64.
        """
        if sign not in (1, -1):
            raise ValueError(f"sign must be +1 or -1, got {sign}")
        if ijk.shape[0] == 0:
            return
        b = self.block_size
        keys = torch.div(ijk, b, rounding_mode="floor")
        local = ijk - keys * b
        lin = (local[:, 0] * b + local[:, 1]) * b + local[:, 2]
        uniq, inverse = unique_coords(keys, return_inverse=True)
        key_list = [tuple(int(v) for v in row) for row in uniq.tolist()]
        if sign > 0:
            n_new = sum(1 for k in key_list if k not in self._slots)
            if n_new > len(self._free):
                self._grow(self.sums.shape[0] + n_new - len(self._free))
        slots = torch.tensor([self._slot_for(k, create=sign > 0) for k in key_list], dtype=torch.int64)
        flat = slots[inverse] * b**3 + lin
        sums_flat = self.sums.view(-1, self.channels)
        counts_flat = self.counts.view(-1)
        sums_flat.index_add_(0, flat, values if sign > 0 else -values)
        counts_flat.index_add_(0, flat, torch.full_like(flat, sign, dtype=torch.int32))
        self.dirty.update(key_list)
        if sign < 0:
            touched = slots.tolist()
            if (self.counts[touched] < 0).any():
                raise ValueError("de-integration made a voxel count negative: the bundle was not integrated with these poses")
            for key, slot in zip(key_list, touched):
                if not bool(self.counts[slot].any()):
                    if bool(self.sums[slot].any()):
                        raise ValueError(f"voxel block {key}: counts reached 0 but feature sums did not")
                    del self._slots[key]
                    self._free.append(slot)

    def add_frame(
        self, features: torch.Tensor, intrinsics_feat: np.ndarray, pose: np.ndarray, max_depth: float, sign: int = 1,
        bounds: Optional[tuple[np.ndarray, np.ndarray]] = None,
    ) -> int:
        """Back-project one frame's fixed-point feature map (C, h, w) int64 and add or
        subtract it (``bounds``: inclusive voxel box the rays are clipped to). Returns the
        number of voxels touched."""
        c, h, w = features.shape
        if c != self.channels:
            raise ValueError(f"feature map has {c} channels, the volume holds {self.channels}")
        ijk, pix = backproject_frame((h, w), intrinsics_feat, pose, self.voxel_size, max_depth, bounds)
        values = features.reshape(c, h * w).T[pix]
        self.accumulate(ijk, values, sign)
        return int(ijk.shape[0])

    # ------------------------------------------------------------------ readout

    def dense(
        self, block_lo: Iterable[int], block_dims: Iterable[int]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean features and counts over a block-aligned box.

        Returns mean (C, X, Y, Z) float32 (0 where count is 0) and counts (X, Y, Z)
        int32, with X = block_dims[0] * block_size, voxel (0,0,0) = block_lo * block_size.
        """
        lo = [int(v) for v in block_lo]
        dims = [int(v) for v in block_dims]
        b = self.block_size
        sums = torch.zeros((dims[0], dims[1], dims[2], b, b, b, self.channels), dtype=torch.int64)
        counts = torch.zeros((dims[0], dims[1], dims[2], b, b, b), dtype=torch.int32)
        for key, slot in self._slots.items():
            rel = [key[d] - lo[d] for d in range(3)]
            if all(0 <= rel[d] < dims[d] for d in range(3)):
                sums[rel[0], rel[1], rel[2]] = self.sums[slot].view(b, b, b, self.channels)
                counts[rel[0], rel[1], rel[2]] = self.counts[slot].view(b, b, b)
        sums = sums.permute(6, 0, 3, 1, 4, 2, 5).reshape(self.channels, dims[0] * b, dims[1] * b, dims[2] * b)
        counts = counts.permute(0, 3, 1, 4, 2, 5).reshape(dims[0] * b, dims[1] * b, dims[2] * b)
        mean = sums.to(torch.float64) / self.scale / counts.clamp(min=1).to(torch.float64)
        return mean.to(torch.float32), counts

    def voxel_counts(self, key: tuple[int, int, int]) -> Optional[torch.Tensor]:
        """Counts (b, b, b) of one block, or None when it is not allocated."""
        slot = self._slots.get(key)
        if slot is None:
            return None
        b = self.block_size
        return self.counts[slot].view(b, b, b)

    # ------------------------------------------------------------------ state

    def state_dict(self) -> dict[str, Any]:
        """Compact state: only allocated blocks, sorted by key (so equal states compare equal)."""
        keys = self.blocks()
        slots = [self._slots[k] for k in keys]
        return {
            "channels": self.channels,
            "voxel_size": self.voxel_size,
            "block_size": self.block_size,
            "frac_bits": self.frac_bits,
            "keys": torch.tensor(keys, dtype=torch.int64).reshape(-1, 3),
            "sums": self.sums[slots].clone(),
            "counts": self.counts[slots].clone(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        for name in ("channels", "block_size", "keys", "sums", "counts"):
            if name not in state:
                raise DataFormatError(f"atlas feature volume state: missing field {name!r}")
        self.__init__(int(state["channels"]), float(state["voxel_size"]), int(state["block_size"]), int(state["frac_bits"]))
        keys = [tuple(int(v) for v in row) for row in torch.as_tensor(state["keys"]).tolist()]
        self._grow(len(keys))
        self._free = list(range(self.sums.shape[0] - 1, len(keys) - 1, -1))
        for i, key in enumerate(keys):
            self._slots[key] = i
        if keys:
            self.sums[: len(keys)] = torch.as_tensor(state["sums"])
            self.counts[: len(keys)] = torch.as_tensor(state["counts"])
