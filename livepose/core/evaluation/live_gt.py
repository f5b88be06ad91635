"""Live ground truth (the paper's Eq. 1): GT_t = Fusion({D^{t_i}}, {P_t^{t_i}}), t_i <= t.

The ground truth at time t fuses the ground-truth depth of every frame up to t, each
placed with its *current* pose estimate at t (not the final or the true pose), since the
reconstruction can only be asked to agree with the poses the SLAM system has issued so
far. It is kept incrementally with the core TSDF engine: between checkpoints only frames
whose pose changed are de-integrated (with the pose they were fused with) and
re-integrated (in one pass, ``TSDFVolume.move_frame``), and new frames are integrated; TSDF de-integration is the exact inverse
of integration, so this equals fusing from scratch (tests/test_live_gt.py).
"""

from __future__ import annotations

import time
from typing import Any, Optional

import numpy as np

from livepose.core.errors import ConfigError
from livepose.core.tsdf import TSDFVolume

__all__ = ["LiveGroundTruth", "selected_frames"]


def selected_frames(t: int, stride: int, n_frames: Optional[int] = None) -> np.ndarray:
    """Indices of the frames the evaluation uses at time t: 0, stride, 2 stride, ... <= t, and t.

    Frame t itself is always in, so the newest surface is never missing from GT_t
    (at the next checkpoint it leaves again unless it is on the stride grid).
    """
    last = t if n_frames is None else min(t, n_frames - 1)
    grid = np.arange(0, last + 1, stride, dtype=np.int64)
    if last >= 0 and (len(grid) == 0 or grid[-1] != last):
        grid = np.append(grid, np.int64(last))
    return grid


class LiveGroundTruth:
    """The live GT volume of one scene, updated at each checkpoint.

    Args:
        dataset: a livepose ``Dataset``; ``dataset.depth(i)`` (H, W) float32 metres
            (0 = invalid) and (3, 3) intrinsics (``dataset.frame(i)`` for objects
            without ``depth``) are read lazily and cached.
        voxel_size, trunc_voxels, max_depth: the TSDF parameters (4 cm, 3 voxels, 3 m).
        stride: use every ``stride``-th frame (0, stride, 2 stride ...).
        depth_cache_mb: the GT depths kept in memory to avoid re-reading files on
            re-integration; beyond it frames are read again (results are the same).
    """

    def __init__(
        self,
        dataset: Any,
        voxel_size: float = 0.04,
        trunc_voxels: float = 3.0,
        max_depth: float = 3.0,
        stride: int = 1,
        depth_cache_mb: float = 512.0,
    ) -> None:
        if not getattr(dataset, "has_depth", True):
            raise ConfigError(
                f"eval: the live ground truth needs depth, but dataset {getattr(dataset, 'name', dataset)!r} "
                f"scene {getattr(dataset, 'scene', '')!r} has none; run with eval.enabled=false"
            )
        self.dataset = dataset
        self.voxel_size = float(voxel_size)
        self.trunc_voxels = float(trunc_voxels)
        self.max_depth = float(max_depth)
        self.stride = int(stride)
        self.volume = self._new_volume()
        #: frame index -> the (4, 4) camera-to-world pose it is fused with now
        self.integrated: dict[int, np.ndarray] = {}
        #: frame index -> the blocks its fusion wrote to (so de-integrating it need not find them again)
        self._blocks: dict[int, np.ndarray] = {}
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._cache_bytes = 0
        self._cache_limit = int(depth_cache_mb * 2**20)
        self._mesh = None
        self.t: Optional[int] = None
        self._restore: Optional[dict[int, np.ndarray]] = None
        #: what the last :meth:`update` did: counts and wall time
        self.last_update: dict[str, float] = {}

    def _new_volume(self) -> TSDFVolume:
        return TSDFVolume(voxel_size=self.voxel_size, trunc_voxels=self.trunc_voxels, max_depth=self.max_depth, color=False)

    # ------------------------------------------------------------------ frames

    def depth_and_intrinsics(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) float32 GT depth in metres and its (3, 3) intrinsics for frame ``index``."""
        hit = self._cache.get(index)
        if hit is not None:
            return hit
        read = getattr(self.dataset, "depth", None)
        if callable(read):  # Dataset.depth: no RGB decoding where the reader can skip it
            depth, K = read(int(index))
        else:  # a duck-typed dataset with only frame()
            frame = self.dataset.frame(int(index))
            depth, K = frame.depth, frame.intrinsics
        if depth is None:
            raise ValueError(f"live ground truth: frame {index} of {getattr(self.dataset, 'scene', '')!r} has no depth")
        item = (np.asarray(depth, dtype=np.float32), np.asarray(K, dtype=np.float64))
        size = item[0].nbytes
        if self._cache_bytes + size <= self._cache_limit:
            self._cache[index] = item
            self._cache_bytes += size
        return item

    def offer(self, index: int, depth: Optional[np.ndarray], intrinsics: np.ndarray) -> bool:
        """Keep a copy of frame ``index``'s depth read by someone else (the run's keyframes), if it will be fused.

        WHY: ``livepose run`` decodes every keyframe's depth for the method; the live GT
        decoded the same PNG again at the next checkpoint (about 3 ms a frame at 540x360).
        The values are those :meth:`depth_and_intrinsics` would read (``Dataset.depth``
        returns what ``Dataset.frame`` does), so the result is bit for bit the same; a
        copy, so a method that changes its frame's array cannot change the ground truth.
        Returns whether it was kept (on the stride grid, not yet cached, within the budget).
        """
        index = int(index)
        if depth is None or index in self._cache or index % self.stride:
            return False
        item = (np.array(depth, dtype=np.float32, copy=True), np.array(intrinsics, dtype=np.float64, copy=True))
        if self._cache_bytes + item[0].nbytes > self._cache_limit:
            return False
        self._cache[index] = item
        self._cache_bytes += item[0].nbytes
        return True

    def target_poses(self, t: int, poses: np.ndarray) -> dict[int, np.ndarray]:
        """frame -> current pose for the selected frames up to t whose pose is valid."""
        arr = np.asarray(poses, dtype=np.float64)
        if arr.size == 0:
            return {}
        if arr.ndim != 3 or arr.shape[1:] != (4, 4):
            raise ValueError(f"live ground truth at t={t}: expected (n, 4, 4) camera-to-world poses, got shape {arr.shape}")
        sel = selected_frames(t, self.stride, len(self.dataset))
        sel = sel[sel < len(arr)]
        chosen = arr[sel]  # (n, 4, 4), a copy
        valid = np.isfinite(chosen).all(axis=(1, 2))
        return {int(i): p for i, p in zip(sel[valid].tolist(), chosen[valid])}

    # ------------------------------------------------------------------ update

    def update(self, t: int, poses: np.ndarray) -> dict[str, float]:
        """Bring the volume to GT_t.

        Args:
            t: the time step (frame index) of the checkpoint.
            poses: (>= t+1, 4, 4) current camera-to-world estimates (metres, OpenCV axes)
                of frames 0..t at time t; non-finite = lost (left out of the fusion).
        Returns:
            counts of new / moved / lost frames and the wall time in ms.
        """
        start = time.perf_counter()
        self._ensure_restored()
        target = self.target_poses(t, poses)
        moved, lost, new = [], [], []
        for i, old in self.integrated.items():
            cur = target.get(i)
            if cur is None:
                lost.append(i)
            elif cur.tobytes() != old.tobytes():  # bit for bit (both finite float64 (4, 4))
                moved.append(i)
        new = [i for i in target if i not in self.integrated]
        for i in sorted(lost):  # forgotten only once removed, so a refusal leaves the bookkeeping true
            depth, K = self.depth_and_intrinsics(i)
            self.volume.deintegrate(depth, K, self.integrated[i], blocks=self._blocks.get(i))
            del self.integrated[i]
            self._blocks.pop(i, None)
        for i in sorted(moved):  # de-integration at the old pose and integration at the new, in one pass
            depth, K = self.depth_and_intrinsics(i)
            pose = target[i].copy()
            self._blocks[i] = self.volume.move_frame(depth, K, self.integrated[i], depth, K, pose,
                                                     old_blocks=self._blocks.get(i))
            self.integrated[i] = pose
        for i in sorted(new):
            depth, K = self.depth_and_intrinsics(i)
            pose = target[i].copy()
            self._blocks[i] = self.volume.integrate(depth, K, pose)
            self.integrated[i] = pose
        if moved or lost or new:
            self._mesh = None
        self.t = int(t)
        self.last_update = {
            "n_new": len(new),
            "n_moved": len(moved),
            "n_lost": len(lost),
            "n_fused": len(self.integrated),
            "ms": 1000.0 * (time.perf_counter() - start),
        }
        return self.last_update

    def rebuild(self, t: int, poses: np.ndarray) -> None:
        """Fuse GT_t from scratch (frames in index order); the reference for the tests."""
        self.volume = self._new_volume()
        self.integrated, self._blocks = {}, {}
        self._restore = None
        self._mesh = None
        self.update(t, poses)

    def mesh(self):  # -> trimesh.Trimesh
        """Marching-cubes mesh of the current volume (cached until the volume changes)."""
        self._ensure_restored()
        if self._mesh is None:
            self._mesh = self.volume.extract_mesh()
        return self._mesh

    # ------------------------------------------------------------------ resume

    def state_dict(self) -> dict[str, Any]:
        """Compact: the frames fused now and the pose each was fused with, not the volume.

        The core TSDF sums integers, so the volume is a pure function of this set of
        (frame, pose) pairs, whatever the order of the integrations and de-integrations
        that led to it; :meth:`load_state_dict` re-fuses it (lazily, at the next use) and
        gets the identical volume (tests/test_live_gt.py checks it).
        """
        idx = np.array(sorted(self.integrated), dtype=np.int64)
        poses = np.stack([self.integrated[int(i)] for i in idx]) if len(idx) else np.zeros((0, 4, 4))
        return {"frames": idx, "poses": poses, "t": -1 if self.t is None else self.t}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        frames, poses = np.asarray(state["frames"], dtype=np.int64), np.asarray(state["poses"], dtype=np.float64)
        if poses.shape != (len(frames), 4, 4):
            raise ValueError(f"live ground truth state: expected ({len(frames)}, 4, 4) poses for {len(frames)} frames, got {poses.shape}")
        self.volume = self._new_volume()
        self.integrated, self._blocks = {}, {}
        self._restore = {int(i): p.copy() for i, p in zip(frames, poses)}  # not views into the caller's array
        self.t = None if int(state["t"]) < 0 else int(state["t"])
        self._mesh = None

    def _ensure_restored(self) -> None:
        """Re-fuse the frames of a loaded state (see :meth:`state_dict`)."""
        restore, self._restore = self._restore, None
        for i in sorted(restore or {}):
            depth, K = self.depth_and_intrinsics(i)
            self._blocks[i] = self.volume.integrate(depth, K, restore[i])
            self.integrated[i] = restore[i]
