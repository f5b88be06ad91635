"""The per-checkpoint evaluator that ``livepose run`` drives (docs/evaluation.md).

At each checkpoint t (a time step at which a bundle was integrated), it brings the live
ground truth to GT_t (paper Eq. 1, incrementally), trims the predicted mesh to what the
cameras up to t saw, and scores it with the NeuralRecon metrics. Everything it does is
timed apart from the reconstruction, so a run can report ``eval_s`` next to ``recon_s``.
"""

from __future__ import annotations

import logging

import math
import time
from dataclasses import asdict, dataclass
from typing import Any, Optional

import numpy as np

from livepose.core.errors import ConfigError
from livepose.core.evaluation.live_gt import LiveGroundTruth, selected_frames
from livepose.core.evaluation.metrics import METRIC_KEYS, mesh_metrics
from livepose.core.evaluation.trim import MeshTrimmer
from livepose.core.tsdf import set_num_threads

log = logging.getLogger("livepose.eval")

__all__ = ["EvalConfig", "eval_config", "OnlineEvaluator"]


@dataclass(frozen=True)
class EvalConfig:
    """The ``eval`` config node (livepose/configs/eval/default.yaml documents each field)."""

    enabled: bool = True
    voxel_size: float = 0.04
    trunc_voxels: float = 3.0
    max_depth: float = 3.0
    stride: int = 1
    trim: bool = True
    trim_scale: float = 0.25
    threshold: float = 0.05
    downsample: float = 0.02
    workers: int = 1
    depth_cache_mb: float = 512.0


def eval_config(cfg: Any = None) -> EvalConfig:
    """An :class:`EvalConfig` from a DictConfig / dict (unknown keys rejected, each field checked).

    Raises ``ConfigError`` naming ``eval.<field>`` and what was expected.
    """
    if cfg is None:
        return EvalConfig()
    if isinstance(cfg, EvalConfig):
        return cfg
    from livepose.core.config import to_plain

    raw = dict(to_plain(cfg))
    known = set(EvalConfig.__dataclass_fields__)
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ConfigError(f"eval: unknown field(s) {unknown}; known fields: {sorted(known)}")
    out = {}
    for name, f in EvalConfig.__dataclass_fields__.items():
        if name not in raw or raw[name] is None:
            continue
        value = raw[name]
        try:
            if f.type in ("bool", bool):
                if not isinstance(value, bool):
                    raise TypeError
                out[name] = value
            elif f.type in ("int", int):
                if isinstance(value, bool) or int(value) != value:
                    raise TypeError
                out[name] = int(value)
            else:
                out[name] = float(value)
        except (TypeError, ValueError, OverflowError):
            raise ConfigError(f"eval.{name}: expected {f.type}, got {value!r}") from None
        if isinstance(out[name], float) and not math.isfinite(out[name]):
            raise ConfigError(f"eval.{name}: expected a finite number, got {value!r}")
    c = EvalConfig(**out)
    positive = ("voxel_size", "trunc_voxels", "max_depth", "threshold", "stride")
    for name in positive:
        if getattr(c, name) <= 0:
            raise ConfigError(f"eval.{name}: expected a positive value, got {getattr(c, name)!r}")
    if c.downsample < 0:
        raise ConfigError(f"eval.downsample: expected >= 0 metres (0 = no downsampling), got {c.downsample!r}")
    if not 0 < c.trim_scale <= 1:
        raise ConfigError(f"eval.trim_scale: expected 0 < trim_scale <= 1, got {c.trim_scale!r}")
    if c.workers == 0 or c.workers < -1:
        raise ConfigError(f"eval.workers: expected -1 (all cores) or an integer >= 1, got {c.workers!r}")
    if c.depth_cache_mb < 0:
        raise ConfigError(f"eval.depth_cache_mb: expected >= 0, got {c.depth_cache_mb!r}")
    return c


class OnlineEvaluator:
    """Scores the online reconstruction at every checkpoint against the live ground truth.

    Args:
        cfg_eval: the ``eval`` config node (or a dict / :class:`EvalConfig`; None = defaults).
        dataset: a livepose ``Dataset`` with depth (``dataset.frame(i).depth``, intrinsics).

    Attributes:
        rows: one dict per checkpoint (see :meth:`checkpoint`).
        elapsed_s: total wall time spent in :meth:`checkpoint` (the evaluation's cost).
    """

    def __init__(self, cfg_eval: Any, dataset: Any) -> None:
        self.cfg = eval_config(cfg_eval)
        self.dataset = dataset
        self.rows: list[dict[str, Any]] = []
        self.elapsed_s = 0.0
        self.live_gt: Optional[LiveGroundTruth] = None
        self._warned_points = False  # a point-cloud output was reported once
        self.trimmer: Optional[MeshTrimmer] = None
        if self.cfg.enabled:
            c = self.cfg
            self.live_gt = LiveGroundTruth(dataset, c.voxel_size, c.trunc_voxels, c.max_depth, c.stride, c.depth_cache_mb)
            if c.trim:
                self.trimmer = MeshTrimmer(c.voxel_size, c.trunc_voxels, c.max_depth, scale=c.trim_scale,
                                           threads=0 if c.workers == -1 else c.workers)

    @property
    def enabled(self) -> bool:
        return self.cfg.enabled

    def offer_frame(self, frame: Any, index: Optional[int] = None) -> None:
        """Frame ``index`` of the dataset (default ``frame.index``), read by the run (a keyframe): its depth is
        kept for the live GT (see :meth:`LiveGroundTruth.offer`)."""
        if self.live_gt is not None and getattr(frame, "depth", None) is not None:
            self.live_gt.offer(frame.index if index is None else index, frame.depth, frame.intrinsics)

    def frames_at(self, t: int) -> np.ndarray:
        """Indices of the frames the live GT and the trimming use at time t."""
        return selected_frames(t, self.cfg.stride, len(self.dataset))

    def _check_poses(self, t: int, poses: Any) -> np.ndarray:
        arr = np.asarray(poses, dtype=np.float64)
        if arr.ndim != 3 or arr.shape[1:] != (4, 4) or arr.shape[0] < t + 1:
            raise ValueError(f"evaluation at t={t}: expected (t+1, 4, 4) = ({t + 1}, 4, 4) current camera-to-world poses, got shape {tuple(arr.shape)}")
        if not 0 <= t < len(self.dataset):
            raise ValueError(f"evaluation: time step t={t} is outside the dataset's frames 0..{len(self.dataset) - 1}")
        return arr[: t + 1]

    def checkpoint(self, t: int, pred_mesh: Any, poses: Any) -> Optional[dict[str, Any]]:
        """Score ``pred_mesh`` (trimesh, world coordinates) at time step ``t``.

        Args:
            t: the time step (frame index) of the checkpoint.
            pred_mesh: the method's current mesh.
            poses: (t+1, 4, 4) current camera-to-world estimates (metres, OpenCV axes) of
                frames 0..t at time t; non-finite rows are lost frames and are skipped.
        Returns:
            ``{t, acc, comp, chamfer, prec, recall, fscore, n_pred_points, n_gt_points,
            eval_ms}`` plus a timing breakdown (gt_ms = gt_fuse_ms + gt_mesh_ms, trim_ms,
            metrics_ms, trim_cull/render/fuse/mesh_ms) and counts (n_views, gt_refused,
            trim_rendered, trim_refused: frames rendered / re-fused this time); also appended to :attr:`rows`.
            None when ``eval.enabled`` is false. When the live ground truth is empty
            (no valid pose, no valid depth) the checkpoint is *not scored*: the six metrics
            are None and ``unscored`` says why (docs/evaluation.md).
        """
        if not self.enabled:
            return None
        if self.cfg.workers == -1:  # all cores: the TSDF engine's own setting (the run's `threads`)
            return self._checkpoint(t, pred_mesh, poses)
        # the evaluation's TSDF updates are small (a 135x90 render, one frame): on eval.workers
        # threads (1 by default) they cost about a fifth less CPU than spread over every core
        previous = set_num_threads(self.cfg.workers)
        try:
            return self._checkpoint(t, pred_mesh, poses)
        finally:
            set_num_threads(previous)

    def _checkpoint(self, t: int, pred_mesh: Any, poses: Any) -> dict[str, Any]:
        start = time.perf_counter()
        t = int(t)
        poses = self._check_poses(t, poses)
        gt_update = self.live_gt.update(t, poses)
        t_upd = time.perf_counter()
        gt = self.live_gt.mesh()
        t_gt = time.perf_counter()
        views = sorted(self.live_gt.integrated)  # selected frames up to t with a valid pose
        row: dict[str, Any] = {"t": t}
        timing = {"gt_fuse_ms": gt_update["ms"], "gt_mesh_ms": 1000 * (t_gt - t_upd),
                  "gt_refused": gt_update["n_new"] + gt_update["n_moved"] + gt_update["n_lost"]}
        if len(gt.vertices) == 0:  # nothing to score against: not scored (never "perfect")
            end = time.perf_counter()
            self.elapsed_s += end - start
            row.update({k: None for k in METRIC_KEYS})
            row.update(n_pred_points=None, n_gt_points=0, eval_ms=1000 * (end - start), gt_ms=1000 * (t_gt - start),
                       trim_ms=0.0, metrics_ms=0.0, n_views=len(views), **timing, unscored=self._unscored_reason(t, views))
            self.rows.append(row)
            return row
        scored = pred_mesh
        points_only = not hasattr(pred_mesh, "faces")  # a trimesh.PointCloud or an (N, 3) array
        if points_only and self.trimmer is not None and not self._warned_points:
            self._warned_points = True
            log.warning("eval: the method's output at step %d is a point cloud, which cannot be rendered for "
                        "trimming: its points are scored untrimmed (checkpoints.csv: trim_skipped)", t)
        if self.trimmer is not None and not points_only:
            scaled = {}
            for i in views:
                depth, K = self.live_gt.depth_and_intrinsics(i)
                (cam,) = self.trimmer.cameras([K], [poses[i]], [depth.shape[:2]])
                scaled[i] = cam
            scored = self.trimmer.update(pred_mesh, scaled)
        t_trim = time.perf_counter()
        m = mesh_metrics(scored, gt, self.cfg.threshold, self.cfg.downsample, workers=self.cfg.workers, with_counts=True)
        end = time.perf_counter()
        self.elapsed_s += end - start
        row.update({k: m[k] for k in METRIC_KEYS})
        row.update(
            n_pred_points=m["n_pred_points"],
            n_gt_points=m["n_gt_points"],
            eval_ms=1000 * (end - start),
            gt_ms=1000 * (t_gt - start),
            trim_ms=1000 * (t_trim - t_gt),
            metrics_ms=1000 * (end - t_trim),
            n_views=len(views),
            **timing,
        )
        if self.trimmer is not None and points_only:
            row.update(trim_skipped=True)
        elif self.trimmer is not None:
            tt = self.trimmer.last_timing
            row.update(
                trim_cull_ms=tt["cull_ms"],
                trim_render_ms=tt["render_ms"],
                trim_fuse_ms=tt["fuse_ms"],
                trim_mesh_ms=tt["mesh_ms"],
                trim_rendered=tt["n_rendered"],
                trim_refused=tt["n_refused"],
            )
        self.rows.append(row)
        return row

    def _unscored_reason(self, t: int, views: list[int]) -> str:
        """Why the live ground truth at t is empty, in words a user can act on."""
        selected = self.frames_at(t)
        if not views:
            return (f"no frame of the {len(selected)} the ground truth uses up to t={t} has a valid pose estimate "
                    "(every pose lost or rejected)")
        c = self.cfg
        n_depth = 0
        for i in views[:16]:
            depth, _ = self.live_gt.depth_and_intrinsics(i)
            d = np.asarray(depth)
            n_depth += int(np.count_nonzero((d > 0) & (d <= c.max_depth) & np.isfinite(d)))
        if n_depth == 0:
            return (f"the {len(views)} frame(s) fused into the ground truth have no valid depth within eval.max_depth="
                    f"{c.max_depth:g} m (all-zero depth, a wrong depth_scale, or eval.max_depth too small)")
        return (f"the {len(views)} frame(s) fused into the ground truth left no surface (depth within "
                f"eval.max_depth={c.max_depth:g} m exists; check the intrinsics, the poses and eval.voxel_size={c.voxel_size:g})")

    @property
    def n_unscored(self) -> int:
        """Checkpoints so far that were not scored (empty live ground truth)."""
        return sum(1 for r in self.rows if r.get("unscored"))

    def summary(self) -> dict[str, Any]:
        """Means over the *scored* checkpoints of acc..fscore (None when none was scored),
        plus ``n_checkpoints``, ``n_unscored_checkpoints`` and ``eval_s``."""
        out: dict[str, Any] = {}
        scored = [r for r in self.rows if r.get("fscore") is not None]
        for k in METRIC_KEYS:
            out[k] = float(np.mean([r[k] for r in scored])) if scored else None
        out["n_checkpoints"] = len(self.rows)
        out["n_unscored_checkpoints"] = len(self.rows) - len(scored)
        out["eval_s"] = float(self.elapsed_s)
        return out

    def gt_mesh(self):  # -> trimesh.Trimesh
        """The live ground-truth mesh of the latest checkpoint (empty before the first)."""
        import trimesh

        if self.live_gt is None or self.live_gt.t is None:
            return trimesh.Trimesh()
        return self.live_gt.mesh()

    def state_dict(self) -> dict[str, Any]:
        """What resuming needs, compact: rows, elapsed time, and the live GT's (frame, pose)
        pairs (a few KB; the volumes are re-fused from them, identically, see
        :meth:`LiveGroundTruth.state_dict`)."""
        return {
            "config": asdict(self.cfg),
            "rows": [dict(r) for r in self.rows],
            "elapsed_s": float(self.elapsed_s),
            "live_gt": None if self.live_gt is None else self.live_gt.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        saved = state.get("config")
        if saved is not None:
            now = asdict(self.cfg)
            diff = {k: (saved.get(k), now[k]) for k in ("voxel_size", "trunc_voxels", "max_depth", "stride", "trim", "trim_scale") if saved.get(k) != now[k]}
            if diff:
                raise ConfigError(f"eval: the resumed state was evaluated with other settings (saved, now): {diff}")
        self.rows = [dict(r) for r in state["rows"]]
        self.elapsed_s = float(state["elapsed_s"])
        if self.live_gt is not None and state.get("live_gt") is not None:
            self.live_gt.load_state_dict(state["live_gt"])
        if self.trimmer is not None:
            self.trimmer.reset()  # a pure function of the mesh and cameras: rebuilt at the next checkpoint
