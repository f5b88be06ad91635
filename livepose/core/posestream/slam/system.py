"""An online RGB-D SLAM with BundleFusion's structure, sized for a CPU.

Per frame t (:meth:`SlamSystem.process`), in this order:

1. **Tracking**: ORB features with depth are matched to the last tracked frame; a RANSAC
   rigid fit (Kabsch, no scale) on the back-projected points gives the motion, which
   Open3D's dense RGB-D odometry refines (accepted only when it stays close to the
   sparse fit). If that fails, the frame is relocalised against the chunk's keyframe, the
   recent keyframes and the visually most similar ones. A frame that registers nowhere is
   *lost*: its estimate is non-finite.
2. **Chunks**: tracked frames form chunks of ``chunk_size`` frames; consecutive chunks
   share one frame, the *keyframe* of the later one. When a chunk is full, its frames
   are optimised together (a small pose graph of the tracking fits plus fits of every
   frame to the chunk's keyframe and to the frame two back): local refinement.
3. **Global pose graph**: one node per keyframe, linked by the chunks' solutions. The
   new keyframe is matched against bounded candidate sets (the recent keyframes, the
   nearby ones by the current estimate, the visually similar ones by a small blurry
   image) with geometric and dense verification; accepted fits are prunable loop edges.
   The graph is re-solved at every chunk and at the last frame.
4. **Issuing**: at t the frame's own estimate; then every frame whose pose moved by more
   than ``reissue_m`` / ``reissue_deg`` since it was last issued is re-issued at t
   (chunk refinements, loop closures, frames lost earlier that registered again).

Ground truth is never read here: the caller passes the anchor pose of the first frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

from livepose.core.posestream.slam.features import FeatureExtractor, FrameFeatures, match_features
from livepose.core.posestream.slam.geometry import invert, ransac_rigid, relative_motion, view_agreement
from livepose.core.posestream.slam.posegraph import Edge, PoseGraph, point_information
from livepose.core.posestream.slam.settings import SlamSettings

__all__ = ["SlamSystem", "Registration"]

#: point noise (metres) the fits' information matrices assume
SIGMA_M = 0.02
#: inliers of a fit must spread at least this much (second singular value, metres): not on a line
MIN_SPREAD_M = 0.03
#: frame-to-frame RANSAC scores its hypotheses on this many matches (most of them are right)
FRAME_SCORE_SUBSET = 256
#: a fit of a chunk frame to the chunk's keyframe must agree this well with the tracking chain
LOCAL_AGREEMENT_M = 0.1
LOCAL_AGREEMENT_DEG = 5.0
#: dense verification of a keyframe match: the share of overlapping depth that must agree, and
#: the least overlap (share of the new keyframe's depth that lands in the other's image)
LOOP_MIN_AGREEMENT = 0.8
LOOP_MIN_OVERLAP = 0.2
LOOP_MIN_NCC = 0.5
#: the edge that ties a new map segment to the old one after a re-initialisation: weak
REINIT_INFORMATION = 1e-4


def _lost() -> np.ndarray:
    p = np.full((4, 4), np.nan)
    p[3] = [0.0, 0.0, 0.0, 1.0]
    return p


@dataclass
class Registration:
    """A verified rigid fit of frame ``src`` to frame ``dst``: ``transform`` maps src's camera into dst's."""

    src: int
    dst: int
    transform: np.ndarray
    information: np.ndarray
    n_inliers: int
    rmse: float
    dense: bool = False


@dataclass
class SmallView:
    """A frame at the dense-odometry size: grey [0, 1] and depth (metres, 0 = invalid), float32 (h, w)."""

    gray: np.ndarray
    depth: np.ndarray
    rgbd: Any = None  # the Open3D RGBDImage, made when dense odometry first needs it


class _SmallViews:
    """Makes small views of frames, and runs Open3D's multi-scale hybrid RGB-D odometry on them."""

    def __init__(self, settings: SlamSettings):
        self.settings = settings
        self.K: Optional[np.ndarray] = None
        self.size: Optional[tuple[int, int]] = None
        self._o3d = None
        if settings.dense:  # import now (a second or so), not inside the first frame's step
            import open3d as o3d
            import open3d.core as o3c

            odo = o3d.t.pipelines.odometry
            self._o3d = (o3d, o3c)
            self._criteria = [odo.OdometryConvergenceCriteria(10), odo.OdometryConvergenceCriteria(5)]

    def view(self, gray: np.ndarray, depth: np.ndarray, K: np.ndarray) -> SmallView:
        import cv2

        s = min(1.0, self.settings.dense_width / float(gray.shape[1]))
        size = (max(16, int(round(gray.shape[1] * s))), max(16, int(round(gray.shape[0] * s))))
        if self.K is None:
            Kd = np.array(K, dtype=np.float64, copy=True)
            Kd[0, :] *= size[0] / gray.shape[1]
            Kd[1, :] *= size[1] / gray.shape[0]
            self.K, self.size = Kd, size
        g = cv2.resize(gray, size, interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        d = cv2.resize(np.where(np.isfinite(depth), depth, 0).astype(np.float32), size, interpolation=cv2.INTER_NEAREST)
        d[(d < self.settings.depth_min_m) | (d > self.settings.depth_max_m)] = 0.0
        return SmallView(g, d)

    def _rgbd(self, v: SmallView) -> Any:
        if v.rgbd is None:
            o3d, o3c = self._o3d
            geo = o3d.t.geometry
            color = np.ascontiguousarray(np.repeat(v.gray[:, :, None], 3, axis=2))
            v.rgbd = geo.RGBDImage(geo.Image(o3c.Tensor(color)), geo.Image(o3c.Tensor(np.ascontiguousarray(v.depth))))
        return v.rgbd

    def refine(self, src: SmallView, dst: SmallView, T: np.ndarray) -> Optional[np.ndarray]:
        """The dense fit of src to dst started from T, or None when it fails or strays from T."""
        s = self.settings
        if self._o3d is None:
            return None  # dense odometry is off
        o3d, o3c = self._o3d
        if getattr(self, "_Kt", None) is None:
            self._Kt = o3c.Tensor(self.K)
        try:
            res = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
                self._rgbd(src), self._rgbd(dst), self._Kt, o3c.Tensor(T), 1.0, s.depth_max_m, self._criteria,
                o3d.t.pipelines.odometry.Method.Hybrid)
        except RuntimeError:  # Open3D: "Singular 6x6 linear system" on flat or empty images
            return None
        Td = res.transformation.numpy()
        if not np.all(np.isfinite(Td)) or res.fitness < 0.2:
            return None
        dt, dr = relative_motion(T, Td)
        if dt > s.dense_max_correction_m or dr > s.dense_max_correction_deg:
            return None
        return Td

    def agreement(self, src: SmallView, dst: SmallView, T: np.ndarray) -> tuple[float, float, float]:
        """(share of overlapping depth that agrees, overlap share, grey NCC) of src moved into dst by T."""
        return view_agreement(src.depth, dst.depth, src.gray, dst.gray, self.K, T)


class SlamSystem:
    """The online SLAM: feed frames in order to :meth:`process`, get the estimates issued.

    Args:
        settings: the knobs (:class:`SlamSettings`).
        anchor: (4, 4) camera-to-world pose given to the first frame that starts the map.
    """

    def __init__(self, settings: SlamSettings, anchor: np.ndarray):
        from livepose.core.posestream.slam.features import require_cv2

        self._cv2 = require_cv2()
        self.s = settings
        self.anchor = np.array(anchor, dtype=np.float64)
        self.extractor = FeatureExtractor(settings.n_features, settings.max_width, settings.depth_min_m,
                                          settings.depth_max_m)
        self.views = _SmallViews(settings)
        self.kf_views: dict[int, SmallView] = {}  # keyframes' small views, for verifying matches against them
        self.graph = PoseGraph(prune_m=settings.loop_prune_m, sigma_m=SIGMA_M)
        self.features: dict[int, FrameFeatures] = {}  # kept for: the chunk, keyframes, the last tracked, lost frames
        self.owner: dict[int, int] = {}  # frame -> keyframe node whose pose it rides on
        self.local: dict[int, np.ndarray] = {}  # frame -> pose in its keyframe's camera
        self.issued: dict[int, np.ndarray] = {}  # frame -> last pose issued (NaN = lost)
        self.keyframes: list[int] = []
        self.chunk: list[int] = []  # member frames of the open chunk; chunk[0] is its keyframe
        self.chunk_edges: list[Edge] = []
        self.prev: Optional[int] = None  # last tracked frame
        self.prev_view: Optional[SmallView] = None
        # every dense verification of a keyframe match: (src, dst, kind, inliers, depth agreement, overlap, grey NCC,
        # accepted, transform); for diagnostics
        self.verifications: list[tuple] = []
        self._view: Optional[SmallView] = None  # the frame being processed
        self.lost_buffer: list[int] = []
        self.lost_run = 0
        self.n_lost = 0
        self.n_dense_accepted = 0
        self.n_reinit = 0
        self.n_frames = 0
        self.loop_edges: list[Edge] = []
        self.riders: dict[int, tuple[int, np.ndarray]] = {}  # recovered lost frame -> (frame it registered to, fit)
        self._recovered_now = False

    # ------------------------------------------------------------------ registration

    def _register(self, src: FrameFeatures, dst: FrameFeatures, min_inliers: int, batches: int = 8,
                  subset: Optional[int] = FRAME_SCORE_SUBSET) -> Optional[Registration]:
        """Sparse match + RANSAC rigid fit of src to dst, verified (inliers, spread).

        ``batches`` bounds RANSAC's adaptive sampling (batches of ``ransac_iterations``):
        generous for tracking, small for the speculative keyframe candidates, most of which
        fail. ``subset``: hypotheses scored on that many matches (see :func:`ransac_rigid`);
        keyframe candidates, with few right matches, are scored on all.
        """
        s = self.s
        ia, ib = match_features(src, dst)
        if len(ia) < min_inliers:
            return None
        rng = np.random.default_rng([s.seed, src.index, dst.index])
        fit = ransac_rigid(src.points[ia], dst.points[ib], s.ransac_threshold_m, s.ransac_iterations, rng, min_inliers,
                           max_iterations=batches * s.ransac_iterations, score_subset=subset)
        if fit is None:
            return None
        pts = src.points[ia][fit.inliers]
        d = pts - pts.mean(axis=0)
        spread = np.sqrt(np.maximum(np.linalg.eigvalsh(d.T @ d / len(pts)), 0.0))  # ascending
        if spread[1] < MIN_SPREAD_M:  # the inliers lie on a line (or a point): the rotation about it is free
            return None
        return Registration(src.index, dst.index, fit.transform, point_information(pts, SIGMA_M), fit.n_inliers, fit.rmse)

    def _verify(self, reg: Registration, src: Optional[SmallView], dst: Optional[SmallView], kind: str) -> Optional[Registration]:
        """Dense verification of a keyframe match: refine it with dense odometry (when enabled),
        then the two depth images must agree under it where they overlap. Sparse features
        on repeated textures can agree on a wrong motion; whole depth images rarely do."""
        if src is None or dst is None:
            return None
        if self.s.dense:
            Td = self.views.refine(src, dst, reg.transform)
            if Td is not None:
                reg.transform, reg.dense = Td, True
        agree, overlap, ncc = self.views.agreement(src, dst, reg.transform)
        ok = agree >= LOOP_MIN_AGREEMENT and overlap >= LOOP_MIN_OVERLAP and ncc >= LOOP_MIN_NCC
        self.verifications.append((reg.src, reg.dst, kind, reg.n_inliers, agree, overlap, ncc, ok, reg.transform))
        return reg if ok else None

    def _edge(self, i: int, j: int, reg: Registration, loop: bool = False, tag: str = "") -> Edge:
        """The graph edge of reg (src j registered to dst i): Z ~ inv(X_i) X_j."""
        return Edge(i, j, reg.transform, reg.information, loop=loop, n_points=reg.n_inliers, tag=tag)

    # ------------------------------------------------------------------ poses

    def pose(self, frame: int) -> np.ndarray:
        """The current camera-to-world estimate of a frame (lost: NaN)."""
        if frame not in self.owner:
            return _lost()
        return self.graph.poses[self.owner[frame]] @ self.local[frame]

    def _attach(self, frame: int, ref: int, T: np.ndarray) -> None:
        """frame rides on ref's keyframe: local = local[ref] @ T (T maps frame's camera into ref's)."""
        self.owner[frame] = self.owner[ref]
        self.local[frame] = self.local[ref] @ T

    def _new_keyframe(self, frame: int, pose: np.ndarray, fixed: bool = False) -> None:
        """A new global node; keyframes are made at the frame being processed (its small view is kept)."""
        self.kf_views[frame] = self._view
        self.graph.add_node(frame, pose, fixed=fixed)
        self.keyframes.append(frame)
        self.owner[frame] = frame
        self.local[frame] = np.eye(4)

    # ------------------------------------------------------------------ the step

    def process(self, index: int, image: np.ndarray, depth: np.ndarray, K: np.ndarray, last: bool = False) -> dict[int, np.ndarray]:
        """Track frame ``index`` (RGB uint8 (H, W, 3), depth (H, W) metres, 0 = invalid, K (3, 3)).

        Returns the estimates issued at this step, {frame: 4x4 camera-to-world}: frame
        ``index`` itself first (NaN when lost), then the re-issued earlier frames.
        ``last`` closes the open chunk and solves the graph one final time.
        """
        cv2 = self._cv2
        self.n_frames += 1
        gray = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
        feats = self.extractor.extract(index, gray, depth, K)
        view = self.views.view(gray, depth, K)
        self._view = view
        out: dict[int, np.ndarray] = {}
        solved = False
        if not self.keyframes:
            if len(feats) >= self.s.min_inliers:
                self._new_keyframe(index, self.anchor, fixed=True)
                self.chunk = [index]
                self._tracked(index, feats, view)
        else:
            reg = self._track(feats, view)
            if reg is None and self.s.reinit_after > 0 and self.lost_run + 1 >= self.s.reinit_after \
                    and len(feats) >= self.s.min_inliers:
                self._reinit(index)
                self.features[index] = feats
                self._recover(feats)
                self._tracked(index, feats, view)
            elif reg is not None:
                self.features[index] = feats
                self._place(index, reg)
                self._tracked(index, feats, view)
                if self.lost_buffer:
                    self._recover(feats)
                if len(self.chunk) >= self.s.chunk_size:
                    self._close_chunk()
                    solved = True
        if index not in self.owner:
            self.n_lost += 1
            self.lost_run += 1
            self.features[index] = feats
            self.lost_buffer.append(index)
            if len(self.lost_buffer) > self.s.recover_lost:
                self.features.pop(self.lost_buffer.pop(0), None)
        if last and self.keyframes:
            if len(self.chunk) >= 2:
                self._close_chunk()
            else:
                self.graph.optimize()
            solved = True
        own = self.pose(index)
        out[index] = own
        self.issued[index] = own
        if solved or self._recovered_now:
            out.update(self._reissue(exclude=index))
        self._recovered_now = False
        return out

    def _tracked(self, index: int, feats: FrameFeatures, view: SmallView) -> None:
        """Bookkeeping for a frame that has a pose: it becomes the tracking reference."""
        self.features[index] = feats
        if self.prev is not None and self.prev not in self.chunk and self.prev not in self.graph.poses:
            self.features.pop(self.prev, None)
        self.prev, self.prev_view = index, view
        self.lost_run = 0

    def _track(self, feats: FrameFeatures, view: SmallView) -> Optional[Registration]:
        """Register the new frame to the last tracked frame, else relocalise against keyframes."""
        s = self.s
        tried: set[int] = set()
        if self.prev is not None:
            reg = self._register(feats, self.features[self.prev], s.min_inliers)
            tried.add(self.prev)
            if reg is not None:
                if self.s.dense and self.prev_view is not None:
                    Td = self.views.refine(view, self.prev_view, reg.transform)
                    if Td is not None:
                        reg.transform, reg.dense = Td, True
                        self.n_dense_accepted += 1
                return reg
        for kf in self._relocalisation_candidates(feats):
            if kf in tried:
                continue
            tried.add(kf)
            reg = self._register(feats, self.features[kf], max(s.min_inliers, s.loop_min_inliers), batches=2, subset=None)
            if reg is not None:
                reg = self._verify(reg, view, self.kf_views.get(kf), "reloc")
            if reg is not None:
                return reg
        return None

    def _relocalisation_candidates(self, feats: FrameFeatures) -> list[int]:
        s = self.s
        cands: list[int] = []
        if self.chunk:
            cands.append(self.chunk[0])
        cands += self.keyframes[::-1][: s.recent_keyframes + 1]
        others = [k for k in self.keyframes if k not in cands]
        if others and s.similar_keyframes:
            sims = np.array([feats.similarity(self.features[k]) for k in others])
            order = np.argsort(-sims)[: s.similar_keyframes]
            cands += [others[k] for k in order if sims[k] >= s.similar_min]
        return list(dict.fromkeys(cands))

    def _place(self, index: int, reg: Registration) -> None:
        """Give the tracked frame its pose: in the open chunk, or as a new chunk after a relocalisation."""
        ref = reg.dst
        if ref in self.chunk:
            self._attach(index, ref, reg.transform)
            self.chunk_edges.append(self._edge(ref, index, reg, tag="track"))
            self.chunk.append(index)
            self._local_pairs(index, exclude=ref)
            return
        # relocalised against a frame outside the open chunk: close it and start a new one here
        if len(self.chunk) >= 2:
            self._close_chunk(overlap=False)
        pose = self.pose(ref) @ reg.transform
        self._new_keyframe(index, pose)
        owner = self.owner[ref]
        edge = Edge(owner, index, self.local[ref] @ reg.transform, reg.information, n_points=reg.n_inliers, tag="reloc")
        self.graph.add_edge(edge)
        self.chunk, self.chunk_edges = [index], []
        self.graph.optimize()
        self._recovered_now = True

    def _local_pairs(self, index: int, exclude: int) -> None:
        """An extra fit inside the chunk: the new frame to the chunk's keyframe (every
        ``local_pairs``-th frame, and the chunk's last, which becomes the next keyframe)."""
        kf = self.chunk[0]
        position = len(self.chunk) - 1
        every = self.s.local_pairs
        if kf in (exclude, index) or not every or (position % every and position != self.s.chunk_size - 1):
            return
        reg = self._register(self.features[index], self.features[kf], self.s.min_inliers)
        if reg is None:
            return
        # the chain of tracking fits since the keyframe predicts this fit well (a few frames of
        # drift): a fit far from it locked onto a repeated texture and is dropped
        dt, dr = relative_motion(self.local[index], reg.transform)
        if dt <= LOCAL_AGREEMENT_M and dr <= LOCAL_AGREEMENT_DEG:
            self.chunk_edges.append(self._edge(kf, index, reg, loop=True, tag="local"))

    def _reinit(self, index: int) -> None:
        """Lost for too long: a new map segment starts at the last known pose (a weak tie to the old map)."""
        self.n_reinit += 1
        if len(self.chunk) >= 2:
            self._close_chunk(overlap=False)
        last = self.prev if self.prev is not None else self.keyframes[-1]
        pose = self.pose(last)
        self._new_keyframe(index, pose)
        T = invert(self.pose(self.owner[last])) @ pose
        self.graph.add_edge(Edge(self.owner[last], index, T, np.eye(6) * REINIT_INFORMATION, tag="reinit"))
        self.chunk, self.chunk_edges = [index], []

    def _recover(self, feats: FrameFeatures) -> None:
        """Tracking is back: re-register the frames lost meanwhile to this frame (newest first)."""
        index = feats.index
        for lost in reversed(self.lost_buffer):
            reg = self._register(self.features[lost], feats, self.s.min_inliers)
            if reg is not None:
                self._attach(lost, index, reg.transform)
                self.riders[lost] = (index, reg.transform)
                self._recovered_now = True
        for lost in self.lost_buffer:
            self.features.pop(lost, None)
        self.lost_buffer = []

    # ------------------------------------------------------------------ chunks and the global graph

    def _close_chunk(self, overlap: bool = True) -> None:
        """Optimise the open chunk locally; its last frame becomes the next keyframe (overlap)."""
        members = self.chunk
        kf = members[0]
        if len(members) >= 3 and self.chunk_edges:
            local = PoseGraph(sigma_m=SIGMA_M)
            for m in members:
                local.add_node(m, self.local[m], fixed=(m == kf))
            for e in self.chunk_edges:
                local.add_edge(e)
            local.optimize()
            for m in members:
                if self.owner.get(m) == kf:
                    self.local[m] = local.poses[m]
            for f, (ref, T) in self.riders.items():  # frames recovered onto chunk members ride along
                if ref in members and self.owner.get(f) == kf:
                    self.local[f] = self.local[ref] @ T
        if overlap and len(members) >= 2:
            last = members[-1]
            info = self._chain_information(members)
            pose = self.graph.poses[kf] @ self.local[last]
            T = self.local[last].copy()
            self._retire_chunk_frames(members)
            self._new_keyframe(last, pose)
            self.graph.add_edge(Edge(kf, last, T, info, tag="chunk"))
            self._loop_closures(last)
            self.chunk, self.chunk_edges = [last], []
        else:
            self._retire_chunk_frames(members)
            self.chunk, self.chunk_edges = [], []
        self.graph.optimize()

    def _retire_chunk_frames(self, members: list[int]) -> None:
        """Drop the features of chunk frames that are neither keyframes nor the tracking reference."""
        for m in members[1:-1]:
            if m != self.prev and m not in self.graph.poses:
                self.features.pop(m, None)

    def _chain_information(self, members: list[int]) -> np.ndarray:
        """Information of the keyframe-to-last-frame edge: the tracking fits' covariances add up."""
        cov = np.zeros((6, 6))
        for e in self.chunk_edges:
            if e.tag == "track":
                cov += np.linalg.inv(e.information + 1e-9 * np.eye(6))
        for e in self.chunk_edges:  # a direct fit of the last frame to the keyframe tightens it
            if e.i == members[0] and e.j == members[-1]:
                return e.information + np.linalg.inv(cov + 1e-12 * np.eye(6))
        return np.linalg.inv(cov + 1e-12 * np.eye(6))

    def _loop_candidates(self, node: int) -> list[int]:
        """Earlier keyframes to match against: recent, nearby, visually similar (each bounded)."""
        s = self.s
        earlier = [k for k in self.keyframes if k != node]
        linked = {e.i for e in self.graph.edges if e.j == node} | {e.j for e in self.graph.edges if e.i == node}
        pool = [k for k in earlier if k not in linked]
        recent = pool[::-1][: s.recent_keyframes]
        rest = [k for k in pool if k not in recent]
        chosen = list(recent)
        if rest and s.nearby_keyframes:
            P = self.graph.poses[node]
            C = np.stack([self.graph.poses[k] for k in rest])
            dist = np.linalg.norm(C[:, :3, 3] - P[:3, 3], axis=1)
            cos = np.clip(C[:, :3, 2] @ P[:3, 2], -1.0, 1.0)
            ok = (dist <= s.nearby_radius_m) & (np.degrees(np.arccos(cos)) <= s.nearby_angle_deg)
            order = [int(k) for k in np.argsort(dist) if ok[k]][: s.nearby_keyframes]
            chosen += [rest[k] for k in order]
        rest = [k for k in rest if k not in chosen]
        if rest and s.similar_keyframes:
            f = self.features[node]
            sims = np.array([f.similarity(self.features[k]) for k in rest])
            order = [int(k) for k in np.argsort(-sims) if sims[k] >= s.similar_min][: s.similar_keyframes]
            chosen += [rest[k] for k in order]
        return chosen

    def _loop_closures(self, node: int) -> None:
        """Match the new keyframe against its candidates; verified fits become loop edges."""
        s = self.s
        feats = self.features[node]
        recent = set(self.keyframes[-(s.recent_keyframes + 2):])
        for cand in self._loop_candidates(node):
            reg = self._register(feats, self.features[cand], s.loop_min_inliers, batches=2, subset=None)
            if reg is not None:
                reg = self._verify(reg, self.kf_views.get(node), self.kf_views.get(cand), "loop")
            if reg is None:
                continue
            edge = self.graph.add_edge(self._edge(cand, node, reg, loop=True, tag="recent" if cand in recent else "loop"))
            if edge.tag == "loop":
                self.loop_edges.append(edge)

    @property
    def loops_accepted(self) -> int:
        """Loop edges to non-recent keyframes that survived the solves (were not pruned)."""
        return sum(1 for e in self.loop_edges if not e.pruned)

    def _reissue(self, exclude: int) -> dict[int, np.ndarray]:
        """Every frame whose current pose differs from its last issued one by more than the threshold."""
        s = self.s
        out: dict[int, np.ndarray] = {}
        frames = [f for f in self.owner if f != exclude]
        if not frames:
            return out
        G = np.stack([self.graph.poses[self.owner[f]] for f in frames])
        L = np.stack([self.local[f] for f in frames])
        P = G @ L
        old = np.stack([self.issued.get(f, _lost()) for f in frames])
        lost = ~np.isfinite(old).all(axis=(1, 2))
        old_safe = np.where(lost[:, None, None], np.eye(4), old)
        D = invert(old_safe) @ P
        dt = np.linalg.norm(D[:, :3, 3], axis=1)
        dr = np.degrees(np.arccos(np.clip((np.trace(D[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)))
        moved = lost | (dt > s.reissue_m) | (dr > s.reissue_deg)
        for k in np.flatnonzero(moved):
            f = frames[int(k)]
            out[f] = P[k]
            self.issued[f] = P[k]
        return dict(sorted(out.items()))

    def stats(self) -> dict[str, Any]:
        return {
            "n_frames": self.n_frames,
            "n_keyframes": len(self.keyframes),
            "n_loops": self.loops_accepted,
            "n_loop_edges_pruned": sum(1 for e in self.loop_edges if e.pruned),
            "n_lost": self.n_lost,
            "n_dense_accepted": self.n_dense_accepted,
            "n_reinit": self.n_reinit,
        }
