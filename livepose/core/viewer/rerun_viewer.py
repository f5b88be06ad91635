"""``viewer=rerun``: a rerun recording (and live view) of a run, on two timelines.

Timelines: ``frame`` (the time step t) and ``checkpoint`` (the index of the scored
checkpoint). Entities (docs/viewer.md)::

    world/prediction               Mesh3D: the method's mesh at every checkpoint (vertex colours when it has them)
    world/ground_truth             Mesh3D: the live ground truth, when it changed (viewer.gt_mesh)
    world/keyframes/kf_NNNNNN      Transform3D: the keyframe's *current* camera-to-world pose
    world/keyframes/kf_NNNNNN/image  Pinhole + Image: its intrinsics and decimated image
    world/trajectory               LineStrips3D: the current poses' camera centres, frames 0..t
    world/update/{stale,new,shift} the cameras of the bundles moved at an update: at their stale
                                   and new poses (frusta), and the shift of each centre
    events                         TextLog: every bundle event with the strategy's action
    metrics/<key>, latency/<kind>_ms  Scalars per checkpoint

Cheap by construction: images are decimated once when a frame becomes a keyframe, a
camera's transform is logged only when its current pose moved, the ground truth only when
the evaluator made a new one, and the meshes are the ones the evaluator just scored
(extracted incrementally). The viewer measures its own time and logs it at the end.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any, Optional

import numpy as np
import rerun as rr

from livepose.core.callbacks import RunCallback, RunContext
from livepose.core.errors import OutputError
from livepose.core.scheduler import Event

__all__ = ["RerunViewer", "STRATEGY_ACTIONS"]

log = logging.getLogger("livepose.viewer")

#: what each bundled strategy does with an update event (the text log's words)
STRATEGY_ACTIONS = {
    "deintegrate": "de-integrate at stale poses, re-integrate at new poses",
    "reintegrate": "re-integrate at new poses (stale part stays)",
    "from_scratch": "rebuild all bundles at current poses",
    "perfect_deintegrate": "rebuild, updated bundles at new poses",
    "no_updates": "ignored (stale poses kept)",
}
METRIC_KEYS = ("fscore", "chamfer", "acc", "comp", "prec", "recall")
_STALE_RGB = (230, 60, 50)
_NEW_RGB = (40, 200, 80)
_GT_RGB = (150, 150, 160, 255)
_POSE_EPS = 1e-3  # metres / matrix entries (1 mm, ~0.06 deg): a keyframe's transform is logged again when it moved more


def _world_coordinates(dataset: Any) -> Optional[Any]:
    """The rerun view coordinates of the scene's up axis (from the GT poses), None when unknown."""
    from livepose.core.datasets.aligned import estimate_up
    from livepose.core.errors import LiveposeError

    gt = getattr(dataset, "gt_poses", None)
    if gt is None:
        return None
    try:
        up = estimate_up(np.asarray(gt), "ground-truth poses")
    except LiveposeError:
        return None
    axis = int(np.argmax(np.abs(up)))
    if abs(up[axis]) < 0.9:
        return None  # tilted: leave rerun's default
    positive = up[axis] > 0
    return {
        (1, True): rr.ViewCoordinates.RIGHT_HAND_Y_UP, (1, False): rr.ViewCoordinates.RIGHT_HAND_Y_DOWN,
        (2, True): rr.ViewCoordinates.RIGHT_HAND_Z_UP, (2, False): rr.ViewCoordinates.RIGHT_HAND_Z_DOWN,
        (0, True): rr.ViewCoordinates.RIGHT_HAND_X_UP, (0, False): rr.ViewCoordinates.RIGHT_HAND_X_DOWN,
    }[(axis, bool(positive))]


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N, 3) float32 unit normals: the sum of the adjacent faces' area-weighted normals, normalised.

    About 5x faster than trimesh's ``vertex_normals`` (no caches, no angle weights, one
    bincount per corner and axis): the viewer computes them at every checkpoint.
    """
    v = np.asarray(vertices, dtype=np.float32)
    f = np.asarray(faces)
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    a, b = p1 - p0, p2 - p0
    cross = (a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
             a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])  # length = twice the face's area
    out = np.empty((len(v), 3), dtype=np.float32)
    for axis in range(3):
        out[:, axis] = sum(np.bincount(f[:, corner], weights=cross[axis], minlength=len(v)) for corner in range(3))
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    np.divide(out, norm, out=out, where=norm > 0)
    return out


def _frustum_strips(poses: np.ndarray, K: list[np.ndarray], sizes: list[tuple[int, int]], depth: float) -> list[np.ndarray]:
    """Wire-frame pyramids (apex at the centre, base at ``depth``) of (V, 4, 4) camera-to-world poses."""
    strips: list[np.ndarray] = []
    for pose, k, (w, h) in zip(poses, K, sizes):
        if not np.isfinite(pose).all():
            continue
        pix = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], dtype=np.float64)
        rays = (np.linalg.inv(k) @ pix.T).T * depth  # camera frame, z = depth
        corners = rays @ pose[:3, :3].T + pose[:3, 3]
        c = pose[:3, 3]
        strips.append(np.vstack([corners, corners[:1]]))
        strips.extend(np.vstack([c, corner]) for corner in corners)
    return strips


class RerunViewer(RunCallback):
    """Logs a run to rerun (a file, the native viewer, or a served web viewer); see the module doc."""

    def __init__(self, cfg: Any) -> None:
        self.cfg = cfg
        self.rec: Optional[rr.RecordingStream] = None
        self.seconds = 0.0  # the viewer's own time in the run's hooks
        self._logged = np.zeros((0, 4, 4))  # the pose last logged of each keyframe, in keyframe order
        self._known_keyframes = 0
        self._gt_logged: Any = None
        self._update_shown = False
        self._n_checkpoint = 0  # checkpoints logged so far
        self._checkpoint_t: Optional[int] = None  # the time step of the latest one

    # ------------------------------------------------------------------ hooks

    def on_run_start(self, ctx: RunContext) -> None:
        start = time.perf_counter()
        c = self.cfg
        label = f"{ctx.method}/{ctx.strategy} on {ctx.dataset.describe()}"
        rec = rr.RecordingStream("livepose")
        sinks: list[Any] = []
        if c.save:
            path = Path(c.save).expanduser()
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                sinks.append(rr.FileSink(str(path)))
            except (OSError, RuntimeError) as exc:
                raise OutputError(f"viewer.save={c.save}: cannot write the recording there ({exc})") from None
        if c.serve:
            server = rr.GrpcServerSink(port=c.grpc_port)
            sinks.append(server)
        if c.spawn:
            rec.spawn(port=c.grpc_port, connect=False)
            sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{c.grpc_port}/proxy"))
        rec.set_sinks(*sinks, default_blueprint=self.blueprint())
        if c.serve:
            rr.serve_web_viewer(web_port=c.web_port, open_browser=False, connect_to=server.uri)
            log.info("viewer: web viewer on http://localhost:%d (data on %s)", c.web_port, server.uri)
        rec.send_recording_name(label)
        self.rec = rec
        coords = _world_coordinates(ctx.dataset)
        if coords is not None:
            rec.log("world", coords, static=True)
        n_views = len(ctx.session.keyframes)
        self._known_keyframes = 0
        self._n_checkpoint = len(ctx.rows)  # a resumed run goes on counting
        if n_views:  # a resumed session: show what it holds already
            self._set_time(max(ctx.start_t - 1, 0), checkpoint=max(self._n_checkpoint - 1, 0))
            self._log_new_keyframes(ctx)
        self.seconds += time.perf_counter() - start

    def on_step(self, ctx: RunContext, t: int, events: list[Event]) -> None:
        start = time.perf_counter()
        self._set_time(t, checkpoint=self._n_checkpoint - 1 if t == self._checkpoint_t else self._n_checkpoint)
        self._log_new_keyframes(ctx)
        current = ctx.session.current_poses(t + 1)
        self._log_moved_cameras(ctx, current)
        if t == self._checkpoint_t or (t - ctx.start_t) % self.cfg.trajectory_every == 0 or t == ctx.n_frames - 1:
            centres = current[:, :3, 3]
            centres = centres[np.isfinite(centres).all(axis=1)]
            if len(centres) >= 2:
                self.rec.log("world/trajectory", rr.LineStrips3D([centres.astype(np.float32)], radii=[0.004],
                                                                 colors=[(80, 140, 255)]))
        self._log_events(ctx, t)
        self.seconds += time.perf_counter() - start

    def on_checkpoint(self, ctx: RunContext, t: int, row: dict[str, Any]) -> None:
        start = time.perf_counter()
        rec = self.rec
        self._set_time(t, checkpoint=self._n_checkpoint)
        self._n_checkpoint += 1
        self._checkpoint_t = t
        rec.log("world/prediction", self._mesh3d(ctx.session.mesh(), None))
        if self.cfg.gt_mesh and ctx.evaluator is not None:
            gt = ctx.evaluator.gt_mesh()
            if gt is not self._gt_logged:  # the live GT is cached until it changes
                rec.log("world/ground_truth", self._mesh3d(gt, _GT_RGB))
                self._gt_logged = gt
        for key in METRIC_KEYS:
            value = row.get(key)
            if value is not None and math.isfinite(float(value)):
                rec.log(f"metrics/{key}", rr.Scalars(float(value)))
        for kind in ("new", "update"):
            ms = [c.event.latency_ms for c in ctx.changes if c.event.kind == kind]
            if ms:
                rec.log(f"latency/{kind}_ms", rr.Scalars(float(sum(ms))))
        self.seconds += time.perf_counter() - start

    def on_run_end(self, ctx: RunContext, metrics: dict[str, Any]) -> None:
        start = time.perf_counter()
        self.close()
        self.seconds += time.perf_counter() - start
        wall = metrics.get("wall_s") or 0.0
        log.info("viewer: %.2f s in the run's hooks (%.1f %% of the run's %.1f s)%s", self.seconds,
                 100.0 * self.seconds / wall if wall else float("nan"), wall,
                 f"; recording {self.cfg.save}" if self.cfg.save else "")

    def close(self) -> None:
        """Flush and close the sinks (the .rrd file is complete after this)."""
        if self.rec is not None:
            self.rec.flush()
            if not (self.cfg.serve or self.cfg.spawn):
                self.rec.disconnect()

    # ------------------------------------------------------------------ parts

    def blueprint(self) -> Any:
        """The default layout: the prediction's 3D view (and the live GT's beside it), the metric
        and latency plots, the event log. The viewer's own panels can change it."""
        import rerun.blueprint as rrb

        views = [rrb.Spatial3DView(name="prediction, cameras, updates", origin="world",
                                   contents=["+ /world/**", "- /world/ground_truth"])]
        if self.cfg.gt_mesh:
            views.append(rrb.Spatial3DView(name="live ground truth", origin="world",
                                           contents=["+ /world/**", "- /world/prediction", "- /world/keyframes/**"]))
        side = rrb.Vertical(
            rrb.TimeSeriesView(name="F-score, precision, recall", origin="metrics",
                               contents=["/metrics/fscore", "/metrics/prec", "/metrics/recall"]),
            rrb.TimeSeriesView(name="Chamfer, accuracy, completeness (m)", origin="metrics",
                               contents=["/metrics/chamfer", "/metrics/acc", "/metrics/comp"]),
            rrb.TimeSeriesView(name="latency per checkpoint (ms)", origin="latency"),
            rrb.TextLogView(name="bundle events", origin="events"),
        )
        return rrb.Blueprint(rrb.Horizontal(rrb.Vertical(*views), side, column_shares=[3, 2]), collapse_panels=False)

    def _set_time(self, t: int, checkpoint: int) -> None:
        """Stamp what follows with time step ``t`` and checkpoint index ``checkpoint``.

        Steps between two checkpoints carry the index of the next one, so scrubbing the
        checkpoint timeline to k shows the cameras and poses of every step up to checkpoint k.
        """
        self.rec.set_time("frame", sequence=int(t))
        self.rec.set_time("checkpoint", sequence=int(checkpoint))

    def _mesh3d(self, mesh: Any, rgba: Optional[tuple[int, int, int, int]]) -> rr.Mesh3D:
        vertices = np.asarray(mesh.vertices, dtype=np.float32)
        faces = np.asarray(mesh.faces, dtype=np.uint32).reshape(-1, 3)
        kwargs: dict[str, Any] = {}
        visual = getattr(mesh, "visual", None)
        coloured = rgba is None and len(vertices) and getattr(visual, "kind", None) == "vertex"
        if coloured:
            kwargs["vertex_colors"] = np.asarray(visual.vertex_colors, dtype=np.uint8)
        else:
            kwargs["albedo_factor"] = rgba or (200, 200, 200, 255)
        if len(faces) and (self.cfg.normals == "all" or (self.cfg.normals == "uncoloured" and not coloured)):
            kwargs["vertex_normals"] = vertex_normals(vertices, faces)
        return rr.Mesh3D(vertex_positions=vertices, triangle_indices=faces, **kwargs)

    def _log_new_keyframes(self, ctx: RunContext) -> None:
        """Pinhole + decimated image of every keyframe selected since the last call."""
        keyframes = ctx.session.keyframes
        for v in keyframes[self._known_keyframes:]:
            frame = ctx.session.keyframe(v)
            path = f"world/keyframes/kf_{v:06d}"
            step = max(1, math.ceil(frame.width / self.cfg.image_width))
            K = np.array(frame.intrinsics, dtype=np.float64)
            K[:2] /= step
            K[2] = (0.0, 0.0, 1.0)
            h, w = math.ceil(frame.height / step), math.ceil(frame.width / step)
            pinhole = rr.Pinhole(image_from_camera=K, resolution=[w, h], image_plane_distance=self.cfg.camera_size)
            if self.cfg.images:
                self.rec.log(f"{path}/image", pinhole, rr.Image(np.ascontiguousarray(frame.image[::step, ::step])))
            else:
                self.rec.log(f"{path}/image", pinhole)
        self._known_keyframes = len(keyframes)

    def _log_moved_cameras(self, ctx: RunContext, current: np.ndarray) -> None:
        """A Transform3D for each keyframe whose current pose moved since it was last logged."""
        views = np.array(ctx.session.keyframes, dtype=np.int64)  # all <= t: ``current`` covers them
        if not len(views):
            return
        n_old = len(self._logged)
        if n_old < len(views):  # new keyframes: never logged (NaN never compares close)
            self._logged = np.concatenate([self._logged, np.full((len(views) - n_old, 4, 4), np.nan)])
        poses = current[views]
        finite = np.isfinite(poses).all(axis=(1, 2))  # a lost camera stays where it was last seen
        close = np.abs(poses - self._logged[: len(views)]).max(axis=(1, 2)) <= _POSE_EPS
        for i in np.flatnonzero(finite & ~close):
            pose = poses[i]
            self._logged[i] = pose
            self.rec.log(f"world/keyframes/kf_{views[i]:06d}", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))

    def _log_events(self, ctx: RunContext, t: int) -> None:
        """The text log of this step's events, and the stale / new cameras of the moved bundles."""
        rec = self.rec
        moved = [c for c in ctx.changes if c.event.kind in ("update", "skipped") and c.event.issued]
        for change in ctx.changes:
            e = change.event
            if e.kind == "new":
                rec.log("events", rr.TextLog(f"bundle {e.bundle_id} new: integrate {len(e.frames)} keyframes "
                                             f"({e.latency_ms:.0f} ms)", level=rr.TextLogLevel.INFO))
            elif e.kind == "update":
                action = STRATEGY_ACTIONS.get(ctx.strategy, f"strategy {ctx.strategy}")
                rec.log("events", rr.TextLog(f"bundle {e.bundle_id} update: {action} (views moved {e.update_distance:.2f} m in all, "
                                             f"{e.latency_ms:.0f} ms)", level=rr.TextLogLevel.WARN))
            else:
                why = STRATEGY_ACTIONS["no_updates"] if e.reason == "strategy" else f"carried over ({e.reason})"
                rec.log("events", rr.TextLog(f"bundle {e.bundle_id} update not applied: {why} (views moved "
                                             f"{e.update_distance:.2f} m in all)", level=rr.TextLogLevel.DEBUG))
        if moved:
            stale_strips, new_strips, origins, vectors = [], [], [], []
            for change in moved:
                if change.stale_poses is None or change.new_poses is None:
                    continue
                frames = [ctx.session.keyframe(v) for v in change.views]
                K = [np.asarray(f.intrinsics, dtype=np.float64) for f in frames]
                sizes = [(f.width, f.height) for f in frames]
                d = 2 * self.cfg.camera_size
                stale_strips += _frustum_strips(change.stale_poses, K, sizes, d)
                new_strips += _frustum_strips(change.new_poses, K, sizes, d)
                ok = np.isfinite(change.stale_poses).all(axis=(1, 2)) & np.isfinite(change.new_poses).all(axis=(1, 2))
                origins.append(change.stale_poses[ok, :3, 3])
                vectors.append(change.new_poses[ok, :3, 3] - change.stale_poses[ok, :3, 3])
            rec.log("world/update/stale", rr.LineStrips3D(stale_strips, colors=[_STALE_RGB], radii=[0.003]))
            rec.log("world/update/new", rr.LineStrips3D(new_strips, colors=[_NEW_RGB], radii=[0.003]))
            rec.log("world/update/shift", rr.Arrows3D(origins=np.concatenate(origins) if origins else np.zeros((0, 3)),
                                                      vectors=np.concatenate(vectors) if vectors else np.zeros((0, 3)),
                                                      colors=[(250, 200, 40)]))
            self._update_shown = True
        elif self._update_shown and any(c.event.kind == "new" for c in ctx.changes):
            for part in ("stale", "new", "shift"):  # the next bundle: the last update's cameras go
                rec.log(f"world/update/{part}", rr.Clear(recursive=False))
            self._update_shown = False
