"""A sparse-block TSDF volume with exact de-integration.

Layout: the scene is cut into cubes of ``block_size``^3 voxels ("blocks"); a Python
dict maps a block's packed coordinate key to a slot in flat pools (one row per block):
``tsdf_sum``, ``weight_sum`` and optionally ``color_sum`` (RGB), all int32 sums.
Only blocks that some frame's truncation band passed through are allocated, so memory
follows the observed surface; a block whose weights all return to 0 is freed. With
``carve_free_space`` a frame also updates every block its rays cross in front of the
surface (the originals' fusion: voxels in front read +1), which erases stale surface
that a frame now sees through, at the cost of allocating the observed free space.

Voxel ``ijk`` (int64) has its centre at ``ijk * voxel_size`` in world coordinates.
The fusion rule is the projective one of NeuralRecon/DeepVideoMVS (Andy Zeng's
tsdf-fusion): ``dist = min(1, (d - z) / trunc)`` for voxels with ``d - z >= -trunc``,
running average tsdf' = (tsdf*W + w*dist) / (W + w); positive in front of the surface,
normalised by the truncation distance ``trunc = trunc_voxels * voxel_size``.
"""

from __future__ import annotations

import json
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Mapping, Optional

import numpy as np

from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.tsdf import _kernels as K_

__all__ = ["TSDFVolume", "set_num_threads"]

_FORMAT = "livepose-tsdf/1"


def _default_threads() -> int:
    """Threads per frame update: LIVEPOSE_TSDF_THREADS, else the usable cores (at most 4)."""
    env = os.environ.get("LIVEPOSE_TSDF_THREADS")
    if env:
        if not env.strip().isdigit() or int(env) < 1:
            raise ConfigError(f"LIVEPOSE_TSDF_THREADS: expected a positive integer, got {env!r}")
        return int(env)
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        n = os.cpu_count() or 1
    return max(1, min(4, n))


_N_THREADS = _default_threads()


def set_num_threads(n: Optional[int]) -> int:
    """Threads per frame update from now on (None: the default, LIVEPOSE_TSDF_THREADS or the
    usable cores, at most 4); returns the previous count, so a caller can put it back.

    Results do not depend on it (the sums are integers, each block is updated by one thread).
    Why: small updates (a 135x90 render) cost more CPU handing blocks to a helper than
    they save, and parallel jobs on one machine should not each use every core.
    """
    global _N_THREADS
    if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
        raise ConfigError(f"TSDF threads: expected a positive integer or None, got {n!r}")
    previous, _N_THREADS = _N_THREADS, _default_threads() if n is None else int(n)
    return previous


_POOL: Optional[ThreadPoolExecutor] = None
_POOL_LOCK = threading.Lock()
#: blocks per chunk that one thread claims at a time
_CHUNK_BLOCKS = 16


def _pool() -> ThreadPoolExecutor:
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=max(1, _N_THREADS - 1), thread_name_prefix="livepose-tsdf")
        return _POOL


_PROJECTIONS: dict[bytes, np.ndarray] = {}


def _projection(k: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(3, 4) K @ world-to-camera of a checked frame, remembered for the last few thousand
    (a frame is de-integrated with the pose it was fused with; the evaluation re-fuses
    unmoved views at every checkpoint)."""
    key = k.tobytes() + pose.tobytes()
    out = _PROJECTIONS.get(key)
    if out is None:
        out = np.ascontiguousarray(k @ np.linalg.inv(pose)[:3])
        out.setflags(write=False)
        if len(_PROJECTIONS) >= 8192:
            _PROJECTIONS.clear()
        _PROJECTIONS[key] = out
    return out


def _block_list(blocks: Any) -> np.ndarray:
    """A caller's ``blocks`` (what :meth:`TSDFVolume.integrate` returned) as (M,) int64.

    Refused unless sorted, unique and >= 0, as integrate returns them: the updates count on
    it (a repeated key fused its block twice, an unsorted list gave blocks the wrong role in
    move_frame's merge); checked in O(M), before anything changes. Returned read-only
    (a writable list is copied first): the volume keeps it among the keys to re-mesh.
    """
    b = np.asarray(blocks)
    expected = "blocks: expected the sorted unique (M,) int64 keys >= 0 that integrate() returned"
    if b.ndim != 1 or b.dtype != np.int64:
        raise ValueError(f"{expected}, got {b.dtype} {tuple(b.shape)}")
    if b.size and (b[0] < 0 or not (b[1:] > b[:-1]).all()):
        raise ValueError(f"{expected}, got {len(b)} keys that are not sorted, unique and >= 0")
    if b.flags.writeable:  # a caller's own list: copied, since the volume keeps it (dirty keys, the return value)
        b = b.copy()
        b.setflags(write=False)
    return b


def _run_chunked(job, n_items: int, chunk: int = _CHUNK_BLOCKS) -> None:
    """Run ``job(start, stop)`` over [0, n_items) in chunks, on this thread and helpers.

    Chunks are claimed under a lock; the caller works too and only waits for chunks a
    helper has actually claimed, so a helper that is slow to be scheduled costs nothing.
    """
    n_chunks = (n_items + chunk - 1) // chunk
    if _N_THREADS == 1 or n_chunks <= 1:
        job(0, n_items)
        return
    lock = threading.Lock()
    state = {"next": 0, "done": 0}
    finished = threading.Event()
    errors: list[BaseException] = []

    def work() -> None:
        while True:
            with lock:
                i = state["next"]
                if i >= n_chunks:
                    return
                state["next"] = i + 1
            try:
                job(i * chunk, min(n_items, (i + 1) * chunk))
            except BaseException as exc:  # surfaced on the calling thread
                errors.append(exc)
            with lock:
                state["done"] += 1
                if state["done"] == n_chunks:
                    finished.set()

    pool = _pool()
    for _ in range(min(_N_THREADS - 1, n_chunks - 1)):
        pool.submit(work)
    work()
    finished.wait()
    if errors:
        raise errors[0]


def _check_intrinsics(intrinsics: Any) -> np.ndarray:
    k = np.ascontiguousarray(np.asarray(intrinsics, dtype=np.float64))
    if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise ValueError(f"intrinsics: expected a finite (3, 3) pinhole matrix with fx, fy > 0, got {k!r}")
    return k


def _check_pose(pose: Any) -> np.ndarray:
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != (4, 4):
        raise ValueError(f"pose: expected a 4x4 camera-to-world matrix, got shape {tuple(p.shape)}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"pose: expected a finite 4x4 camera-to-world matrix, got non-finite values:\n{p}")
    return np.ascontiguousarray(p)


class TSDFVolume:
    """Sparse voxel-block TSDF whose :meth:`deintegrate` exactly undoes :meth:`integrate`.

    Args:
        voxel_size: voxel edge in metres.
        trunc_voxels: truncation distance in voxels (trunc = trunc_voxels * voxel_size).
        max_depth: depth beyond this (metres) is ignored, as if invalid.
        depth_scale: uint16 depth maps are divided by this to get metres (1000 = mm).
        block_size: voxels per block edge.
        color: also average an RGB colour per voxel (mesh vertex colours).
        carve_free_space: also update the blocks between the camera and the truncation
            band (free space, tsdf +1), as KinectFusion / NeuralRecon's and DeepVideoMVS's
            fusion do over their dense volumes. A frame's blocks still depend on the frame
            alone, so :meth:`deintegrate` stays exact.

    Weights are stored in units of 1/16: a weight is rounded to that grid, and the
    same weight must be given to :meth:`deintegrate` as to :meth:`integrate`. A voxel's
    accumulated weight may reach 131072 (frames of weight 1); beyond, integrate raises.
    """

    def __init__(
        self,
        voxel_size: float = 0.04,
        trunc_voxels: float = 3.0,
        max_depth: float = 3.0,
        depth_scale: float = 1.0,
        block_size: int = 8,
        color: bool = False,
        carve_free_space: bool = False,
    ) -> None:
        if not (math.isfinite(voxel_size) and voxel_size > 0):
            raise ValueError(f"voxel_size: expected a positive number of metres, got {voxel_size!r}")
        if not (math.isfinite(trunc_voxels) and trunc_voxels > 0):
            raise ValueError(f"trunc_voxels: expected a positive number of voxels, got {trunc_voxels!r}")
        if not (max_depth > 0):
            raise ValueError(f"max_depth: expected a positive number of metres, got {max_depth!r}")
        if not (math.isfinite(depth_scale) and depth_scale > 0):
            raise ValueError(f"depth_scale: expected a positive number, got {depth_scale!r}")
        if int(block_size) != block_size or not 2 <= int(block_size) <= 32:
            raise ValueError(f"block_size: expected an integer in 2..32, got {block_size!r}")
        self.voxel_size = float(voxel_size)
        self.trunc_voxels = float(trunc_voxels)
        self.max_depth = float(max_depth)
        self.depth_scale = float(depth_scale)
        self.block_size = int(block_size)
        self.color = bool(color)
        if not isinstance(carve_free_space, (bool, np.bool_)):
            raise ValueError(f"carve_free_space: expected true or false, got {carve_free_space!r}")
        if carve_free_space and not math.isfinite(max_depth):
            raise ValueError("carve_free_space: needs a finite max_depth (the rays are carved up to it)")
        self.carve_free_space = bool(carve_free_space)
        self._clear(capacity=64)

    # ------------------------------------------------------------------ properties

    @property
    def trunc(self) -> float:
        """Truncation distance in metres."""
        return self.trunc_voxels * self.voxel_size

    @property
    def n_blocks(self) -> int:
        """Number of allocated blocks (each holds at least one observed voxel)."""
        return len(self._index)

    def memory_bytes(self) -> int:
        """Bytes of the voxel pools (allocated capacity) plus the block index."""
        pools = self._tsdf_sum.nbytes + self._weight_sum.nbytes + self._coords.nbytes
        if self._color_sum is not None:
            pools += self._color_sum.nbytes
        return int(pools + 100 * len(self._index))  # ~100 B per dict entry

    # ------------------------------------------------------------------ storage

    def _clear(self, capacity: int) -> None:
        m = self.block_size**3
        self._index: dict[int, int] = {}
        self._coords = np.zeros((capacity, 3), dtype=np.int64)
        self._tsdf_sum = np.zeros((capacity, m), dtype=np.int32)
        self._weight_sum = np.zeros((capacity, m), dtype=np.int32)
        self._color_sum = np.zeros((capacity, m, 3), dtype=np.int32) if self.color else None
        self._free: list[int] = list(range(capacity - 1, -1, -1))
        #: incremental meshing (livepose.core.tsdf.mesh): chunk key -> mesh piece of the
        #: last extraction (None: none yet), and the block keys touched since
        self._mesh_cache: Optional[dict[int, tuple]] = None
        self._dirty_keys: list[np.ndarray] = []

    def _grow(self, needed: int) -> None:
        old = self._coords.shape[0]
        new = max(old * 2, old + needed, 64)

        def grow(a: np.ndarray) -> np.ndarray:
            out = np.zeros((new,) + a.shape[1:], dtype=a.dtype)
            out[:old] = a
            return out

        self._coords = grow(self._coords)
        self._tsdf_sum = grow(self._tsdf_sum)
        self._weight_sum = grow(self._weight_sum)
        if self._color_sum is not None:
            self._color_sum = grow(self._color_sum)
        self._free.extend(range(new - 1, old - 1, -1))

    def _mark_dirty(self, keys: np.ndarray) -> None:
        """Remember blocks whose sums may change (only needed once a mesh is cached)."""
        if self._mesh_cache is not None:
            self._dirty_keys.append(keys)

    def _take_dirty_keys(self) -> np.ndarray:
        """The block keys touched since the last mesh extraction (and forget them)."""
        keys, self._dirty_keys = self._dirty_keys, []
        return np.concatenate(keys) if keys else np.zeros(0, dtype=np.int64)

    def _allocate(self, keys: np.ndarray, slots: np.ndarray) -> np.ndarray:
        """Give the blocks ``keys`` whose ``slots`` entry is -1 a free slot (``slots`` is filled in);
        returns their positions in ``keys``."""
        new = np.flatnonzero(slots < 0)
        if new.size:
            if new.size > len(self._free):
                self._grow(new.size - len(self._free))
            free = self._free
            new_slots = np.array([free.pop() for _ in range(new.size)], dtype=np.int64)
            slots[new] = new_slots
            self._coords[new_slots] = K_.unpack_keys(keys[new])
            for key, slot in zip(keys[new].tolist(), new_slots.tolist()):
                self._index[key] = slot
        return new

    def _release(self, keys: list[int], slots: np.ndarray) -> None:
        """Forget blocks (their sums are already all zero)."""
        for key, slot in zip(keys, slots.tolist()):
            del self._index[key]
            self._tsdf_sum[slot] = 0
            self._weight_sum[slot] = 0
            if self._color_sum is not None:
                self._color_sum[slot] = 0
            self._free.append(slot)

    # ------------------------------------------------------------------ fusion

    def _prepare(self, depth: Any, intrinsics: Any, pose: Any, weight: float, color: Any):
        d = np.asarray(depth)
        if d.ndim != 2:
            raise ValueError(f"depth: expected an (H, W) map, got shape {tuple(d.shape)}")
        if d.dtype == np.uint16:
            d = d.astype(np.float32) / np.float32(self.depth_scale)
        elif not np.issubdtype(d.dtype, np.floating):
            raise ValueError(f"depth: expected float metres or uint16 (divided by depth_scale), got dtype {d.dtype}")
        d = np.ascontiguousarray(d, dtype=np.float32)
        k = _check_intrinsics(intrinsics)
        p = _check_pose(pose)
        if not (math.isfinite(weight) and weight > 0):
            raise ValueError(f"weight: expected a positive number, got {weight!r}")
        wq = int(round(weight * K_.WEIGHT_SCALE))
        if not 1 <= wq <= 1024 * K_.WEIGHT_SCALE:
            raise ValueError(f"weight: expected a value in [{1 / K_.WEIGHT_SCALE}, 1024], got {weight!r}")
        if self.color:
            if color is None:
                raise ValueError(
                    "color: this volume averages colour (color=True); pass the frame's (H, W, 3) uint8 image, "
                    "the same to integrate and deintegrate"
                )
            c = np.asarray(color)
            if c.shape != d.shape + (3,) or c.dtype != np.uint8:
                raise ValueError(
                    f"color: expected uint8 (H, W, 3) = {d.shape + (3,)} like the depth map, got {c.dtype} {tuple(c.shape)}"
                )
            c = np.ascontiguousarray(c)
        else:
            c = np.zeros((1, 1, 3), dtype=np.uint8)
        return d, k, p, wq, c

    def _touched_keys(self, depth: np.ndarray, k: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """Sorted unique keys of the blocks this frame's truncation band touches (with
        ``carve_free_space``: its rays from the camera to the far end of the band)."""
        block_m = self.block_size * self.voxel_size
        # sample pixels so that neighbours are < 1/4 block apart at max_depth
        pixel_m = max(self.max_depth, 1e-6) / max(k[0, 0], k[1, 1])
        stride = int(min(8, max(1, block_m / pixel_m / 4)))
        n_samples = int(math.ceil(2 * self.trunc / (block_m / 2))) + 1
        keys = K_.touched_block_keys(  # sorted, unique
            depth, k, pose, self.voxel_size, self.block_size, self.trunc, self.max_depth, stride, n_samples
        )
        if self.carve_free_space:  # the band's blocks too, so carving never loses surface
            step = block_m / 2
            n_max = int(math.ceil((self.max_depth + self.trunc) / step)) + 2
            rays = K_.carved_block_keys(
                depth, k, pose, self.voxel_size, self.block_size, self.trunc, self.max_depth, stride, step, n_max
            )
            keys = np.unique(np.concatenate([keys, rays[rays >= 0]]))
        keys.setflags(write=False)  # handed out by integrate & co. and kept as dirty keys: nobody may write into it
        return keys

    def _run(self, slots: np.ndarray, d, k, pose, c, wq: int) -> np.ndarray:
        projection = _projection(k, pose)
        color_sum = self._color_sum if self._color_sum is not None else np.zeros((1, 1, 3), dtype=np.int32)
        use_color = self._color_sum is not None  # _prepare requires the (H, W, 3) image then (even H = 1)
        stats = np.zeros((slots.shape[0], 4), dtype=np.int64)

        def job(start: int, stop: int) -> None:
            K_.update_blocks(
                stats, start, stop, slots, self._coords, self._tsdf_sum, self._weight_sum, color_sum, d, c,
                use_color, projection, self.voxel_size, self.block_size, self.trunc, self.max_depth, wq,
            )

        _run_chunked(job, slots.shape[0])
        return stats

    def integrate(self, depth: Any, intrinsics: Any, pose: Any, weight: float = 1.0, color: Any = None,
                  blocks: Optional[np.ndarray] = None) -> np.ndarray:
        """Fuse one depth map.

        Args:
            depth: (H, W) float32 metres, 0 = invalid; uint16 is divided by ``depth_scale``.
            intrinsics: (3, 3) pinhole matrix of the depth map.
            pose: (4, 4) camera-to-world (metres, OpenCV axes).
            weight: the frame's weight (stored in units of 1/16).
            color: (H, W, 3) uint8 RGB aligned with the depth; required when the volume
                has ``color=True``, ignored otherwise.
            blocks: what an earlier call with this depth, intrinsics and pose returned (see
                below), to skip finding them again; anything else breaks exact de-integration.
        Returns:
            (M,) int64 sorted keys (read-only) of the blocks this frame writes to, a function of depth,
            intrinsics and pose alone. A caller that keeps fused frames (the evaluation)
            passes them back as ``blocks`` to the :meth:`deintegrate` of the same frame.
        """
        d, k, p, wq, c = self._prepare(depth, intrinsics, pose, weight, color)
        keys = self._touched_keys(d, k, p) if blocks is None else _block_list(blocks)
        self._integrate_keys(keys, d, k, p, wq, c)
        return keys

    def _integrate_keys(self, keys: np.ndarray, d, k, p, wq: int, c) -> None:
        """:meth:`integrate` of a prepared frame into the blocks ``keys`` (sorted unique)."""
        if keys.size == 0:
            return
        self._mark_dirty(keys)
        key_list = keys.tolist()
        index = self._index
        slots = np.fromiter((index.get(key, -1) for key in key_list), dtype=np.int64, count=len(key_list))
        new = self._allocate(keys, slots)
        stats = self._run(slots, d, k, p, c, wq)
        if stats[:, 3].any():
            self._run(slots, d, k, p, c, -wq)  # modular integer sums: this restores the state exactly
            self._release_empty(key_list, slots, new)
            raise ValueError(
                f"integrate: {int(stats[:, 3].sum())} voxels would pass the maximum accumulated weight "
                f"{K_.MAX_WEIGHT_Q / K_.WEIGHT_SCALE:g}; integrate fewer frames or with smaller weights"
            )
        # new blocks that no voxel centre of this frame landed in are not kept
        self._release_empty(key_list, slots, new, stats)

    def _release_empty(self, key_list: list[int], slots: np.ndarray, new: np.ndarray, stats=None) -> None:
        """Free the newly allocated blocks ``new`` that hold no observed voxel (all when stats is None)."""
        empty_new = new if stats is None else new[stats[new, 2] == 0]
        if empty_new.size:
            self._release([key_list[i] for i in empty_new.tolist()], slots[empty_new])

    def deintegrate(self, depth: Any, intrinsics: Any, pose: Any, weight: float = 1.0, color: Any = None,
                    blocks: Optional[np.ndarray] = None) -> None:
        """Remove a frame fused earlier: the same arguments as its :meth:`integrate` call.

        ``pose`` is the (4, 4) camera-to-world (metres, OpenCV axes) the frame was
        integrated with. Voxels whose weight returns to 0 become unobserved; blocks with
        no observed voxel left are freed. Raises ``ValueError`` (and leaves the volume
        unchanged) when the frame was evidently never integrated (a weight would go
        negative). ``blocks``: what that :meth:`integrate` returned (optional).
        """
        d, k, p, wq, c = self._prepare(depth, intrinsics, pose, weight, color)
        self._deintegrate_keys(self._touched_keys(d, k, p) if blocks is None else _block_list(blocks), d, k, p, wq, c)

    def _deintegrate_keys(self, keys: np.ndarray, d, k, p, wq: int, c) -> None:
        """:meth:`deintegrate` of a prepared frame from the blocks ``keys`` (sorted unique)."""
        if keys.size == 0:
            return
        self._mark_dirty(keys)
        key_list = keys.tolist()
        index = self._index
        slots = np.fromiter((index.get(key, -1) for key in key_list), dtype=np.int64, count=len(key_list))
        present = np.flatnonzero(slots >= 0)
        slots = slots[present]
        stats = self._run(slots, d, k, p, c, -wq)
        if stats[:, 1].any():
            self._run(slots, d, k, p, c, wq)  # integer sums: this restores the state exactly
            raise ValueError(
                "deintegrate: this frame (depth, intrinsics, pose, weight) was not integrated into this volume; "
                f"{int(stats[:, 1].sum())} voxel weights would become negative. Pass the pose it was integrated with."
            )
        dead = np.flatnonzero(stats[:, 2] == 0)
        if dead.size:
            self._release([key_list[present[i]] for i in dead.tolist()], slots[dead])

    def _swap_plan(self, keys_old: np.ndarray, keys_new: np.ndarray):
        """Blocks of a swap of one frame for another: (keys, roles (1 old, 2 new, 3 both), slots,
        key list, positions newly allocated); blocks absent now hold no term of the old frame."""
        keys, roles = K_.merge_roles(keys_old, keys_new)
        index = self._index
        slots = np.fromiter((index.get(key, -1) for key in keys.tolist()), dtype=np.int64, count=keys.shape[0])
        roles[slots < 0] &= 2  # an absent block holds no term of the old frame (its integration kept no voxel there)
        keep = roles > 0
        keys, roles, slots = keys[keep], roles[keep], slots[keep]
        key_list = keys.tolist()
        return keys, roles, slots, key_list, self._allocate(keys, slots)

    def _refuse_swap(self, what: str, old: str, stats: np.ndarray, undo, key_list: list, slots: np.ndarray,
                     new: np.ndarray) -> None:
        """After a swap pass: undo it and raise when a weight went negative or past the maximum."""
        bad_negative, bad_overflow = int(stats[:, 1].sum()), int(stats[:, 3].sum())
        if not (bad_negative or bad_overflow):
            return
        undo()  # integer sums: this restores the state exactly
        self._release_empty(key_list, slots, new)
        if bad_negative:
            raise ValueError(
                f"{what}: the {old} (with these intrinsics, pose and weight) was not integrated into this volume; "
                f"{bad_negative} voxel weights would become negative. Pass the fused one and its pose."
            )
        raise ValueError(
            f"{what}: {bad_overflow} voxels would pass the maximum accumulated weight "
            f"{K_.MAX_WEIGHT_Q / K_.WEIGHT_SCALE:g}; integrate fewer frames or with smaller weights"
        )

    def replace_depth(
        self,
        old_depth: Any,
        new_depth: Any,
        intrinsics: Any,
        pose: Any,
        weight: float = 1.0,
        old_color: Any = None,
        new_color: Any = None,
        old_blocks: Optional[np.ndarray] = None,
    ) -> np.ndarray:
        """Swap a fused depth map for another of the same camera: the volume becomes exactly
        what ``deintegrate(old_depth, ...)`` then ``integrate(new_depth, ...)`` leaves.
        ``old_blocks``: what fusing the old map returned (optional, see :meth:`integrate`);
        returns the new map's blocks likewise.

        Why: when the two maps differ in a few pixels (a re-rendered view), most blocks
        would get back the sums they had. One pass (:func:`_kernels.replace_blocks`) adds
        the difference of the two terms: a block that both maps touch and whose voxels
        all project (a box around its projected corners, 2 pixels wider) onto pixels
        where the maps (and colours) agree is skipped, and so is every voxel whose pixel
        agrees; only the other blocks are marked for the next incremental
        :meth:`extract_mesh`. ``pose`` (4, 4) camera-to-world (metres, OpenCV axes).
        Raises ``ValueError`` like :meth:`deintegrate` / :meth:`integrate` (checked on
        the voxels updated), leaving the volume unchanged.
        """
        d_old, k, p, wq, c_old = self._prepare(old_depth, intrinsics, pose, weight, old_color)
        d_new, _, _, _, c_new = self._prepare(new_depth, intrinsics, pose, weight, new_color)
        if d_old.shape != d_new.shape:
            raise ValueError(f"replace_depth: the two depth maps differ in size, {d_old.shape} and {d_new.shape}")
        use_color = self._color_sum is not None
        n_changed, sat = K_.changed_pixels_table(d_old, d_new, c_old, c_new, use_color)  # summed-area table
        keys_old = self._touched_keys(d_old, k, p) if old_blocks is None else _block_list(old_blocks)
        if n_changed == 0:
            return keys_old  # the terms cancel everywhere
        keys_new = self._touched_keys(d_new, k, p)
        keys, roles, slots, key_list, new = self._swap_plan(keys_old, keys_new)
        if use_color:
            colors = (c_old, c_new, self._color_sum)
        else:
            colors = (np.zeros((1, 1, 3), dtype=np.uint8),) * 2 + (np.zeros((1, 1, 3), dtype=np.int32),)
        stats = self._run_replace(slots, roles, d_old, d_new, colors, sat, k, p, wq, use_color)
        visited = stats[:, 4] == 1
        self._refuse_swap("replace_depth", "old depth map", stats,
                          lambda: self._run_replace(slots, roles, d_old, d_new, colors, sat, k, p, -wq, use_color),
                          key_list, slots, new)
        self._mark_dirty(keys[visited])
        dead = np.flatnonzero(visited & (stats[:, 2] == 0))
        if dead.size:  # blocks left without an observed voxel (new blocks no voxel landed in, too)
            self._release([key_list[i] for i in dead.tolist()], slots[dead])
        return keys_new

    def move_frame(
        self,
        old_depth: Any,
        old_intrinsics: Any,
        old_pose: Any,
        new_depth: Any,
        new_intrinsics: Any,
        new_pose: Any,
        weight: float = 1.0,
        old_color: Any = None,
        new_color: Any = None,
        old_blocks: Optional[np.ndarray] = None,
    ) -> np.ndarray:
        """Replace a fused frame by another, typically the same camera at a corrected pose:
        the volume becomes exactly what ``deintegrate(old_depth, old_intrinsics, old_pose)``
        then ``integrate(new_depth, new_intrinsics, new_pose)`` leaves.

        Why: after a bundle update the evaluation moves hundreds of frames; their old and
        new blocks are mostly the same, and one pass (:func:`_kernels.move_blocks`) visits
        each once. ``old_blocks``: what fusing the old frame returned (optional, see
        :meth:`integrate`); returns the new frame's blocks likewise. Raises ``ValueError``
        like :meth:`deintegrate` / :meth:`integrate`, leaving the volume unchanged.
        """
        d_old, k_old, p_old, wq, c_old = self._prepare(old_depth, old_intrinsics, old_pose, weight, old_color)
        d_new, k_new, p_new, _, c_new = self._prepare(new_depth, new_intrinsics, new_pose, weight, new_color)
        keys_old = self._touched_keys(d_old, k_old, p_old) if old_blocks is None else _block_list(old_blocks)
        keys_new = self._touched_keys(d_new, k_new, p_new)
        keys, roles, slots, key_list, new = self._swap_plan(keys_old, keys_new)
        if keys.size == 0:
            return keys_new
        self._mark_dirty(keys)
        use_color = self._color_sum is not None
        color_sum = self._color_sum if use_color else np.zeros((1, 1, 3), dtype=np.int32)
        proj_old, proj_new = _projection(k_old, p_old), _projection(k_new, p_new)
        stats = np.zeros((slots.shape[0], 4), dtype=np.int64)

        def run(wq_: int) -> None:
            def job(start: int, stop: int) -> None:
                K_.move_blocks(stats, start, stop, slots, roles, self._coords, self._tsdf_sum, self._weight_sum, color_sum,
                               d_old, d_new, c_old, c_new, use_color, proj_old, proj_new, self.voxel_size, self.block_size,
                               self.trunc, self.max_depth, wq_)

            _run_chunked(job, slots.shape[0])

        run(wq)
        self._refuse_swap("move_frame", "old frame", stats, lambda: run(-wq), key_list, slots, new)
        dead = np.flatnonzero(stats[:, 2] == 0)
        if dead.size:  # blocks left without an observed voxel (new blocks no voxel landed in, too)
            self._release([key_list[i] for i in dead.tolist()], slots[dead])
        return keys_new

    def _run_replace(self, slots: np.ndarray, roles: np.ndarray, d_old, d_new, colors, sat: np.ndarray,
                     k: np.ndarray, pose: np.ndarray, wq: int, use_color: bool) -> np.ndarray:
        """:func:`_kernels.replace_blocks` over ``slots`` on the TSDF threads; (n, 5) stats."""
        projection = _projection(k, pose)
        stats = np.zeros((slots.shape[0], 5), dtype=np.int64)
        c_old, c_new, color_sum = colors

        def job(start: int, stop: int) -> None:
            K_.replace_blocks(
                stats, start, stop, slots, roles, self._coords, self._tsdf_sum, self._weight_sum, color_sum,
                d_old, d_new, c_old, c_new, use_color, sat, projection, self.voxel_size, self.block_size,
                self.trunc, self.max_depth, wq,
            )

        _run_chunked(job, slots.shape[0])
        return stats

    # ------------------------------------------------------------------ read-out

    def _sorted_slots(self) -> tuple[np.ndarray, np.ndarray]:
        keys = np.fromiter(self._index.keys(), dtype=np.int64, count=len(self._index))
        slots = np.fromiter(self._index.values(), dtype=np.int64, count=len(self._index))
        order = np.argsort(keys, kind="stable")
        return keys[order], slots[order]

    def _observed(self):
        """Slots, (block row, local index) of every observed voxel and their (i, j, k) order."""
        _, slots = self._sorted_slots()
        rows, local = np.nonzero(self._weight_sum[slots] > 0)
        B = self.block_size
        offsets = np.stack([local // (B * B), (local // B) % B, local % B], axis=1)
        ijk = self._coords[slots[rows]] * B + offsets
        order = np.lexsort((ijk[:, 2], ijk[:, 1], ijk[:, 0]))
        return slots[rows[order]], local[order], ijk[order]

    def voxels(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Observed voxels, sorted by (i, j, k).

        Returns:
            ijk (M, 3) int64 voxel indices (centre at ``ijk * voxel_size``),
            tsdf (M,) float32 in units of the truncation (positive in front),
            weight (M,) float32 accumulated weight.
        """
        slot, local, ijk = self._observed()
        w = self._weight_sum[slot, local]
        tsdf = (self._tsdf_sum[slot, local] / (w * np.float64(K_.DIST_SCALE))).astype(np.float32)
        weight = w.astype(np.float32) / np.float32(K_.WEIGHT_SCALE)
        return ijk.astype(np.int64), tsdf, weight

    def voxel_colors(self) -> np.ndarray:
        """(M, 3) float32 RGB (0..255) of the observed voxels, in the order of :meth:`voxels`."""
        if self._color_sum is None:
            raise ValueError("voxel_colors: this volume was made with color=False")
        slot, local, _ = self._observed()
        w = self._weight_sum[slot, local].astype(np.float64)
        return (self._color_sum[slot, local] / w[:, None]).astype(np.float32)

    def is_observed(self, points: Any) -> np.ndarray:
        """(N,) bool: whether the voxel nearest to each world point (N, 3) has weight > 0."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        ijk = np.floor(pts / self.voxel_size + 0.5).astype(np.int64)
        B = self.block_size
        blocks = np.floor_divide(ijk, B)
        local = ijk - blocks * B
        keys = K_.pack_keys(blocks).tolist()
        slots = np.fromiter((self._index.get(k, -1) for k in keys), dtype=np.int64, count=len(keys))
        out = np.zeros(len(keys), dtype=bool)
        hit = slots >= 0
        if hit.any():
            idx = (local[hit, 0] * B + local[hit, 1]) * B + local[hit, 2]
            out[hit] = self._weight_sum[slots[hit], idx] > 0
        return out

    def extract_mesh(self):
        """Marching cubes over the observed voxels -> ``trimesh.Trimesh`` (world metres).

        A cube is meshed only when all 8 of its corner voxels are observed, so no face
        lies on the boundary of unobserved space. Vertex colours when ``color=True``.
        Incremental: only the chunks that integrate / deintegrate touched since the last
        call are meshed again; the result is identical to meshing everything.
        """
        from livepose.core.tsdf.mesh import extract_mesh

        return extract_mesh(self)

    # ------------------------------------------------------------------ copy / state

    def params(self) -> dict[str, Any]:
        return {
            "voxel_size": self.voxel_size,
            "trunc_voxels": self.trunc_voxels,
            "max_depth": self.max_depth,
            "depth_scale": self.depth_scale,
            "block_size": self.block_size,
            "color": self.color,
            "carve_free_space": self.carve_free_space,
        }

    def copy(self) -> "TSDFVolume":
        """An independent deep copy."""
        out = TSDFVolume(**self.params())
        out._index = dict(self._index)
        out._coords = self._coords.copy()
        out._tsdf_sum = self._tsdf_sum.copy()
        out._weight_sum = self._weight_sum.copy()
        out._color_sum = None if self._color_sum is None else self._color_sum.copy()
        out._free = list(self._free)
        # the pieces are never modified in place, so the copy may share them
        out._mesh_cache = None if self._mesh_cache is None else dict(self._mesh_cache)
        out._dirty_keys = list(self._dirty_keys)
        return out

    def state_dict(self) -> dict[str, Any]:
        """Parameters and the allocated blocks, sorted by block key (plain numpy arrays)."""
        _, slots = self._sorted_slots()
        state: dict[str, Any] = {
            "format": _FORMAT,
            "params": self.params(),
            "dist_scale": K_.DIST_SCALE,
            "weight_scale": K_.WEIGHT_SCALE,
            "block_coords": self._coords[slots].copy(),
            "tsdf_sum": self._tsdf_sum[slots].copy(),
            "weight_sum": self._weight_sum[slots].copy(),
        }
        if self._color_sum is not None:
            state["color_sum"] = self._color_sum[slots].copy()
        return state

    def load_state_dict(self, state: Mapping[str, Any], source: str = "state_dict") -> None:
        """Restore :meth:`state_dict` output (parameters included)."""
        def need(key: str) -> Any:
            if key not in state:
                raise DataFormatError(f"{source}: missing field {key!r} of a TSDFVolume state")
            return state[key]

        if need("format") != _FORMAT:
            raise DataFormatError(f"{source}: field 'format' is {state['format']!r}, expected {_FORMAT!r}")
        if int(need("dist_scale")) != K_.DIST_SCALE or int(need("weight_scale")) != K_.WEIGHT_SCALE:
            raise DataFormatError(f"{source}: fields 'dist_scale'/'weight_scale' do not match this engine")
        params = dict(need("params"))
        try:
            TSDFVolume.__init__(self, **params)
        except TypeError as exc:
            raise DataFormatError(f"{source}: field 'params' is not a TSDFVolume parameter set: {exc}") from exc
        coords = np.asarray(need("block_coords"), dtype=np.int64)
        m = self.block_size**3
        n = coords.shape[0] if coords.ndim == 2 else -1
        arrays = {"tsdf_sum": (np.int32, (n, m)), "weight_sum": (np.int32, (n, m))}
        if self.color:
            arrays["color_sum"] = (np.int32, (n, m, 3))
        if coords.ndim != 2 or coords.shape[1] != 3:
            raise DataFormatError(f"{source}: field 'block_coords' must be (N, 3), got {tuple(coords.shape)}")
        got = {}
        for key, (dtype, shape) in arrays.items():
            a = np.asarray(need(key))
            if a.shape != shape:
                raise DataFormatError(f"{source}: field {key!r} must have shape {shape}, got {tuple(a.shape)}")
            got[key] = a.astype(dtype)
        if (got["weight_sum"] < 0).any():
            raise DataFormatError(f"{source}: field 'weight_sum' holds negative weights")
        self._clear(capacity=max(64, n))
        self._coords[:n] = coords
        self._tsdf_sum[:n] = got["tsdf_sum"]
        self._weight_sum[:n] = got["weight_sum"]
        if self.color:
            self._color_sum[:n] = got["color_sum"]
        keys = K_.pack_keys(coords).tolist()
        if len(set(keys)) != n:
            raise DataFormatError(f"{source}: field 'block_coords' lists a block twice")
        self._index = dict(zip(keys, range(n)))
        self._free = list(range(self._coords.shape[0] - 1, n - 1, -1))

    def save(self, path: str | os.PathLike) -> None:
        """Write the volume to ``path`` (an ``.npz`` file)."""
        state = self.state_dict()
        arrays = {k: v for k, v in state.items() if isinstance(v, np.ndarray)}
        meta = {k: v for k, v in state.items() if not isinstance(v, np.ndarray)}
        with open(path, "wb") as fh:
            np.savez(fh, meta=np.array(json.dumps(meta)), **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "TSDFVolume":
        """Read a volume written by :meth:`save`."""
        try:
            with np.load(path, allow_pickle=False) as data:
                state = {k: data[k] for k in data.files}
        except (OSError, ValueError) as exc:
            raise DataFormatError(f"{path}: not a TSDF volume file ({exc})") from exc
        if "meta" not in state:
            raise DataFormatError(f"{path}: missing field 'meta' of a TSDF volume file")
        meta = json.loads(str(state.pop("meta")))
        state.update(meta)
        vol = cls()
        vol.load_state_dict(state, source=str(path))
        return vol

    def __repr__(self) -> str:
        return (
            f"TSDFVolume(voxel_size={self.voxel_size}, trunc_voxels={self.trunc_voxels}, max_depth={self.max_depth}, "
            f"block_size={self.block_size}, color={self.color}, carve_free_space={self.carve_free_space}, "
            f"n_blocks={self.n_blocks})"
        )
