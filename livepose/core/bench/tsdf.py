"""``livepose bench tsdf``: our TSDF engine against Open3D's tensor ``VoxelBlockGrid``.

Both engines get the same frames, already decoded in memory (reading PNGs is not
timed), the same voxel size, truncation (in voxels), block resolution, maximum depth
and colour. Ours: integrate every frame, extract a mesh, de-integrate every frame
(the volume must end empty). Open3D: ``compute_unique_block_coordinates`` +
``integrate`` per frame (the allocation step is part of the work our ``integrate``
does too), then ``extract_triangle_mesh``. Both are warmed up first (numba compile,
Open3D's first call), so steady-state per-frame times are compared.

The engines alternate frame by frame, over ``repeats`` passes; a frame's time is its
fastest over the passes (Open3D integrates twice per pass, so it gets twice the
samples), and the figure is the mean over frames. On a shared machine this drops the
transient load spikes that otherwise swing a run by a factor of two.

``tsdf.carve_free_space=true`` benchmarks our engine with free-space carving (every
block a frame's rays cross in front of the surface is updated too); Open3D's
``VoxelBlockGrid`` only allocates the truncation band, so the ratio then prices the
carving, and the block and memory rows show what it allocates.

Open3D's legacy ``ScalableTSDFVolume`` is not used: in open3d 0.20 it returns empty
meshes on this data.
"""

from __future__ import annotations

import json
import os
import platform
import time
from typing import Any, Sequence

import numpy as np

from livepose.core.errors import ConfigError


def _load_frames(cfg: Any) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """(depth float32 m, rgb uint8, K (3, 3), pose (4, 4) camera-to-world) per frame."""
    from livepose.core.datasets import open_dataset

    dataset = open_dataset(cfg.dataset)
    n = len(dataset)
    if cfg.max_frames is not None:
        n = min(n, int(cfg.max_frames))
    frames = []
    for i in range(n):
        f = dataset.frame(i)
        if f.depth is None:
            raise ConfigError(f"bench tsdf: dataset {dataset.describe()} has no depth (frame {i})")
        if f.gt_pose is None or not np.all(np.isfinite(f.gt_pose)):
            continue  # lost tracking: no pose to fuse with
        frames.append((np.ascontiguousarray(f.depth, np.float32), np.ascontiguousarray(f.image), f.intrinsics, f.gt_pose))
    if not frames:
        raise ConfigError(f"bench tsdf: dataset {dataset.describe()} gave no frame with depth and a valid pose")
    return frames


class _Ours:
    """Our engine, stepped frame by frame."""

    def __init__(self, p: dict, carve: bool = False) -> None:
        from livepose.core.tsdf import TSDFVolume

        self.make = lambda: TSDFVolume(**p, carve_free_space=carve)
        self.vol = self.make()

    def warm_up(self, frame) -> None:
        d, c, k, pose = frame  # numba compile (or cache load) is not part of the figures
        warm = self.make()
        warm.integrate(d, k, pose, color=c)
        warm.deintegrate(d, k, pose, color=c)
        warm.integrate(d, k, pose, color=c)
        warm.extract_mesh()

    def reset(self) -> None:
        self.vol = self.make()

    def integrate(self, frame) -> None:
        d, c, k, pose = frame
        self.vol.integrate(d, k, pose, color=c)

    def deintegrate(self, frame) -> None:
        d, c, k, pose = frame
        self.vol.deintegrate(d, k, pose, color=c)

    def mesh_faces(self) -> int:
        return int(len(self.vol.extract_mesh().faces))


class _Open3D:
    """Open3D's tensor VoxelBlockGrid with the same parameters, stepped frame by frame."""

    def __init__(self, p: dict, block_count: int) -> None:
        import open3d as o3d
        import open3d.core as o3c

        self.o3d, self.o3c, self.p, self.block_count = o3d, o3c, p, block_count
        self.grid = self.make()
        self.last_touch_s = 0.0

    def make(self):
        o3c, p = self.o3c, self.p
        names = ("tsdf", "weight", "color") if p["color"] else ("tsdf", "weight")
        dtypes = (o3c.float32,) * len(names)
        channels = ((1), (1), (3)) if p["color"] else ((1), (1))
        return self.o3d.t.geometry.VoxelBlockGrid(names, dtypes, channels, voxel_size=p["voxel_size"],
                                                  block_resolution=p["block_size"], block_count=self.block_count,
                                                  device=self.o3c.Device("CPU:0"))

    def convert(self, frame):
        """Open3D tensors of a frame, made before timing (our engine gets numpy arrays as they are)."""
        d, c, k, pose = frame
        o3d, o3c = self.o3d, self.o3c
        return (
            o3d.t.geometry.Image(o3c.Tensor(d)),
            o3d.t.geometry.Image(o3c.Tensor(c)).to(o3c.float32),
            o3c.Tensor(np.asarray(k, np.float64)),
            o3c.Tensor(np.linalg.inv(pose)),  # world-to-camera
        )

    def reset(self) -> None:
        self.grid = self.make()

    def integrate(self, item, grid=None) -> None:
        grid = grid or self.grid
        p = self.p
        depth, color, k, extrinsic = item
        t0 = time.perf_counter()
        coords = grid.compute_unique_block_coordinates(depth, k, extrinsic, 1.0, p["max_depth"], p["trunc_voxels"])
        self.last_touch_s = time.perf_counter() - t0
        if p["color"]:
            grid.integrate(coords, depth, color, k, extrinsic, 1.0, p["max_depth"], p["trunc_voxels"])
        else:
            grid.integrate(coords, depth, k, extrinsic, 1.0, p["max_depth"], p["trunc_voxels"])

    def mesh_faces(self) -> int:
        mesh = self.grid.extract_triangle_mesh(weight_threshold=1.0)
        return int(mesh.triangle.indices.shape[0]) if "indices" in mesh.triangle else 0


def _timed(fn, *args) -> float:
    t0 = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t0


def run_pass(frames, items, ours: _Ours, theirs: _Open3D) -> dict[str, Any]:
    """One pass, both engines interleaved frame by frame so that load spikes on a shared
    machine hit both alike: integrate all; mesh; de-integrate all (ours) while Open3D
    integrates the same frame into a fresh grid (a second, load-matched reference).

    Returns per-frame seconds (arrays) and per-pass figures."""
    ours.reset()
    theirs.reset()
    n = len(frames)
    o_int, t_int, o_deint, t_int2 = (np.zeros(n) for _ in range(4))
    touch = np.zeros((2, n))
    for i, (frame, item) in enumerate(zip(frames, items)):
        o_int[i] = _timed(ours.integrate, frame)
        t_int[i] = _timed(theirs.integrate, item)
        touch[0, i] = theirs.last_touch_s
    blocks, memory = ours.vol.n_blocks, ours.vol.memory_bytes()
    t0 = time.perf_counter()
    o_faces = ours.mesh_faces()
    o_mesh = time.perf_counter() - t0
    t0 = time.perf_counter()
    t_faces = theirs.mesh_faces()
    t_mesh = time.perf_counter() - t0
    t_blocks = int(theirs.grid.hashmap().size())
    second = theirs.make()
    for i, (frame, item) in enumerate(zip(frames, items)):
        o_deint[i] = _timed(ours.deintegrate, frame)
        t_int2[i] = _timed(theirs.integrate, item, second)
        touch[1, i] = theirs.last_touch_s
    if ours.vol.n_blocks != 0:
        raise RuntimeError(f"bench tsdf: {ours.vol.n_blocks} blocks left after de-integrating every frame")
    return {
        "ours_integrate": o_int,
        "ours_deintegrate": o_deint,
        # both Open3D passes integrate every frame into an empty grid
        "open3d_integrate": np.stack([t_int, t_int2]),
        "open3d_touch": touch,
        "ours_mesh_ms": 1e3 * o_mesh,
        "open3d_mesh_ms": 1e3 * t_mesh,
        "ours_blocks": blocks,
        "open3d_blocks": t_blocks,
        "ours_memory_mb": memory / 1e6,
        "ours_faces": o_faces,
        "open3d_faces": t_faces,
    }


def _per_frame_best_ms(runs: list[dict], key: str) -> float:
    """Mean over frames of each frame's fastest time over all passes (ms): transient load
    spikes of a shared machine drop out, for both engines alike."""
    samples = np.concatenate([np.atleast_2d(r[key]) for r in runs], axis=0)
    return float(1e3 * samples.min(axis=0).mean())


def _best(runs: list[dict], key: str) -> float:
    return min(r[key] for r in runs)


def main(argv: Sequence[str]) -> int:
    from livepose.core.config import compose

    cfg = compose("bench_tsdf", list(argv))
    p = {
        "voxel_size": float(cfg.tsdf.voxel_size),
        "trunc_voxels": float(cfg.tsdf.trunc_voxels),
        "max_depth": float(cfg.tsdf.max_depth),
        "block_size": int(cfg.tsdf.block_size),
        "color": bool(cfg.tsdf.color),
    }
    repeats = int(cfg.get("repeats", 1) or 1)
    carve = cfg.tsdf.get("carve_free_space", False)
    if not isinstance(carve, bool):
        raise ConfigError(f"bench tsdf: tsdf.carve_free_space: expected true or false, got {carve!r}")
    frames = _load_frames(cfg)
    ours = _Ours(p, carve)
    ours.warm_up(frames[0])
    probe = ours.make()  # untimed: our block count sizes Open3D's hash map (it grows, but rehashing would be timed)
    for f in frames:
        probe.integrate(f[0], f[2], f[3], color=f[1])
    theirs = _Open3D(p, block_count=max(1024, int(1.5 * probe.n_blocks)))
    del probe
    items = [theirs.convert(f) for f in frames]
    theirs.integrate(items[0], theirs.make())  # warm-up
    runs = [run_pass(frames, items, ours, theirs) for _ in range(repeats)]
    o_int, o_deint = _per_frame_best_ms(runs, "ours_integrate"), _per_frame_best_ms(runs, "ours_deintegrate")
    t_int, t_touch = _per_frame_best_ms(runs, "open3d_integrate"), _per_frame_best_ms(runs, "open3d_touch")
    o_mesh, t_mesh = _best(runs, "ours_mesh_ms"), _best(runs, "open3d_mesh_ms")
    h, w = frames[0][0].shape
    print(f"TSDF benchmark: {len(frames)} frames {w}x{h}, voxel {p['voxel_size'] * 100:g} cm, "
          f"trunc {p['trunc_voxels']:g} voxels, blocks of {p['block_size']}^3, max depth {p['max_depth']:g} m, "
          f"colour {'on' if p['color'] else 'off'}, carving {'on (ours only)' if carve else 'off'}; {os.cpu_count()} CPUs ({platform.machine()}); "
          f"{repeats} interleaved passes, per frame the fastest")
    print(f"{'':<30}{'livepose':>12}{'Open3D':>12}{'ratio':>8}")
    print(f"{'integrate (ms/frame)':<30}{o_int:>12.2f}{t_int:>12.2f}{o_int / t_int:>8.2f}")
    print(f"{'  Open3D block allocation':<30}{'':>12}{t_touch:>12.2f}")
    print(f"{'  Open3D voxel update':<30}{'':>12}{t_int - t_touch:>12.2f}{o_int / (t_int - t_touch):>8.2f}")
    print(f"{'de-integrate (ms/frame)':<30}{o_deint:>12.2f}{'n/a':>12}{o_deint / t_int:>8.2f}")
    print(f"{'mesh extraction (ms)':<30}{o_mesh:>12.1f}{t_mesh:>12.1f}{o_mesh / t_mesh:>8.2f}")
    r0 = runs[0]
    print(f"{'blocks':<30}{r0['ours_blocks']:>12d}{r0['open3d_blocks']:>12d}")
    print(f"{'mesh faces':<30}{r0['ours_faces']:>12d}{r0['open3d_faces']:>12d}")
    print(f"{'volume memory (MB)':<30}{r0['ours_memory_mb']:>12.1f}")
    print("ratio = livepose / Open3D integrate per frame (allocation + update for both; "
          "de-integration has no Open3D counterpart)")
    result = {
        "voxel_size": p["voxel_size"],
        "carve_free_space": carve,
        "frames": len(frames),
        "ours_integrate_ms": round(o_int, 3),
        "ours_deintegrate_ms": round(o_deint, 3),
        "ours_mesh_ms": round(o_mesh, 1),
        "open3d_integrate_ms": round(t_int, 3),
        "open3d_mesh_ms": round(t_mesh, 1),
        "integrate_ratio": round(o_int / t_int, 3),
        "deintegrate_ratio": round(o_deint / t_int, 3),
        "ours_blocks": int(r0["ours_blocks"]),
        "open3d_blocks": int(r0["open3d_blocks"]),
        "ours_memory_mb": round(float(r0["ours_memory_mb"]), 1),
    }
    print(json.dumps(result))
    return 0
