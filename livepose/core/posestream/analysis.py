"""What a pose stream means for a reconstruction: keyframes, tracking smoothness, bundle updates.

``livepose posestream stats`` prints these beside the long-horizon update statistics of
:func:`~livepose.core.posestream.ops.stream_stats` (docs/data.md):

* :func:`initial_estimates` / :func:`relative_pose_error`: how smooth the tracking is, as
  the relative pose error (RPE, one frame apart) of each frame's first estimate against a
  reference trajectory (the ground truth, or the stream's own final estimates);
* :func:`replay_filter`: the stream replayed through the scheduler's own keyframe, bundle
  and update filter (``filter=``), with a method that does nothing, so the keyframe and
  bundle-update counts are those a ``livepose run`` of any method would see;
* :func:`updates_per_frame`: how many later estimates each frame receives.

All poses are 4x4 camera-to-world (metres, OpenCV camera axes); non-finite = lost.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

from livepose.core.posestream.stream import PoseStream


def _valid(poses: np.ndarray) -> np.ndarray:
    """(N,) True where a (N, 4, 4) pose has finite rotation and translation."""
    return np.isfinite(np.asarray(poses)[:, :3, :]).all(axis=(1, 2))


def initial_estimates(stream: PoseStream, n_frames: Optional[int] = None) -> np.ndarray:
    """(N, 4, 4) each frame's first estimate: the last one issued at t = f (NaN when lost or absent).

    That is the tracking estimate the scheduler sees when frame f arrives (several lines
    issued at f for frame f: the last wins, as in ``poses_at``).
    """
    n = stream.n_frames if n_frames is None else int(n_frames)
    out = np.full((n, 4, 4), np.nan)
    own = np.flatnonzero((stream.issued == stream.frame) & (stream.frame < n))
    out[stream.frame[own]] = stream.poses[own]  # later lines overwrite earlier ones: the last wins
    return out


def final_estimates(stream: PoseStream, n_frames: Optional[int] = None) -> np.ndarray:
    """(N, 4, 4) each frame's last estimate in the stream (NaN where it is lost)."""
    n = stream.n_frames if n_frames is None else int(n_frames)
    return stream.poses_at(int(stream.issued.max()) if len(stream) else 0, n)


@dataclass
class RelativePoseError:
    """RPE one frame apart: per frame pair (f-1, f), the error of the estimated relative motion.

    Attributes:
        frames: (K,) the second frame f of every pair where both estimates and both
            references are valid.
        trans_m: (K,) translation error, metres.
        rot_deg: (K,) rotation error, degrees.
        motion_m: (K,) how far the reference camera moved between the two frames, metres.
    """

    frames: np.ndarray
    trans_m: np.ndarray
    rot_deg: np.ndarray
    motion_m: np.ndarray

    def summary(self) -> dict[str, Optional[float]]:
        """Median and 95th percentile (translation mm, rotation deg), and the median motion (mm)."""
        if self.frames.size == 0:
            return {"rpe_pairs": 0, "rpe_trans_median_mm": None, "rpe_trans_p95_mm": None,
                    "rpe_rot_median_deg": None, "rpe_rot_p95_deg": None, "motion_median_mm": None}
        return {
            "rpe_pairs": int(self.frames.size),
            "rpe_trans_median_mm": float(1000.0 * np.median(self.trans_m)),
            "rpe_trans_p95_mm": float(1000.0 * np.percentile(self.trans_m, 95)),
            "rpe_rot_median_deg": float(np.median(self.rot_deg)),
            "rpe_rot_p95_deg": float(np.percentile(self.rot_deg, 95)),
            "motion_median_mm": float(1000.0 * np.median(self.motion_m)),
        }


def relative_pose_error(estimates: np.ndarray, reference: np.ndarray) -> RelativePoseError:
    """RPE of ``estimates`` (N, 4, 4) against ``reference`` (N, 4, 4), one frame apart.

    For each f with all four poses valid: E = (R_{f-1}^-1 R_f)^-1 (P_{f-1}^-1 P_f), P the
    estimates and R the reference; the translation error is |t(E)|, the rotation error
    the angle of rot(E) (Sturm et al.'s RPE with delta = 1 frame).
    """
    P = np.asarray(estimates, dtype=np.float64)
    R = np.asarray(reference, dtype=np.float64)
    if P.shape != R.shape or P.ndim != 3 or P.shape[1:] != (4, 4):
        raise ValueError(f"relative_pose_error: expected two (N, 4, 4) arrays of one size, got {P.shape} and {R.shape}")
    ok = _valid(P) & _valid(R)
    pair = np.flatnonzero(ok[1:] & ok[:-1]) + 1
    if pair.size == 0:
        empty = np.zeros(0)
        return RelativePoseError(pair.astype(np.int64), empty, empty, empty)

    def relative(T: np.ndarray) -> np.ndarray:
        a, b = T[pair - 1], T[pair]
        inv_a = np.zeros_like(a)
        inv_a[:, :3, :3] = np.transpose(a[:, :3, :3], (0, 2, 1))
        inv_a[:, :3, 3] = -np.einsum("nji,nj->ni", a[:, :3, :3], a[:, :3, 3])
        inv_a[:, 3, 3] = 1.0
        return inv_a @ b

    d_est, d_ref = relative(P), relative(R)
    inv_ref = np.zeros_like(d_ref)
    inv_ref[:, :3, :3] = np.transpose(d_ref[:, :3, :3], (0, 2, 1))
    inv_ref[:, :3, 3] = -np.einsum("nji,nj->ni", d_ref[:, :3, :3], d_ref[:, :3, 3])
    inv_ref[:, 3, 3] = 1.0
    e = inv_ref @ d_est
    trans = np.linalg.norm(e[:, :3, 3], axis=1)
    return RelativePoseError(pair.astype(np.int64), trans, np.degrees(rotation_angles(e[:, :3, :3])), np.linalg.norm(d_ref[:, :3, 3], axis=1))


def rotation_angles(rot: np.ndarray) -> np.ndarray:
    """(K,) angles in radians of (K, 3, 3) rotations, from sine and cosine together.

    ``arccos((trace - 1) / 2)`` alone loses small angles: a pose file's rotation that is
    orthonormal to 1e-5 (the hololens sample's) moves the trace by as much as a 0.3 deg
    turn does, while the skew part keeps its 1e-5 as an error of that size.
    """
    R = np.asarray(rot, dtype=np.float64)
    cos = (np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0
    skew = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    return np.arctan2(np.linalg.norm(skew, axis=1) / 2.0, cos)


def updates_per_frame(stream: PoseStream, n_frames: Optional[int] = None) -> np.ndarray:
    """(N,) how many estimates each frame receives after its own frame (its updates)."""
    n = stream.n_frames if n_frames is None else int(n_frames)
    later = (stream.issued > stream.frame) & (stream.frame < n)
    return np.bincount(stream.frame[later], minlength=n)[:n]


def count_distribution(counts: np.ndarray) -> dict[str, Any]:
    """Median / p95 / max of per-frame update counts and the % of frames per count bin."""
    c = np.asarray(counts, dtype=np.int64)
    if c.size == 0:
        return {"median": None, "p95": None, "max": None, "percent_by_count": {}}
    edges = [0, 1, 2, 3, 5, 10, 20, 50, 100]
    labels = ["0", "1", "2", "3-4", "5-9", "10-19", "20-49", "50-99", ">=100"]
    bins = np.digitize(c, edges[1:])  # 0 -> "0", 1 -> "1", ...
    share = np.bincount(bins, minlength=len(labels)) * 100.0 / c.size
    return {
        "median": float(np.median(c)),
        "p95": float(np.percentile(c, 95)),
        "max": int(c.max()),
        "percent_by_count": {lab: round(float(s), 2) for lab, s in zip(labels, share) if s > 0},
    }


# ----------------------------------------------------------------------------- the filter replay


@dataclass
class FilterReplay:
    """The scheduler's decisions on a stream: keyframes, bundles and bundle updates.

    Attributes:
        n_frames: time steps replayed.
        keyframes: keyframe indices, in order.
        bundle_created: (B,) time step each bundle was created at.
        update_t: (U,) time step of every bundle update the filter issued.
        update_bundle: (U,) which bundle each update was for.
    """

    n_frames: int
    keyframes: list[int]
    bundle_created: np.ndarray
    update_t: np.ndarray
    update_bundle: np.ndarray
    meta: dict = field(default_factory=dict)

    @property
    def n_bundles(self) -> int:
        return int(self.bundle_created.size)

    @property
    def n_updates(self) -> int:
        return int(self.update_t.size)

    def growth(self, parts: int = 4) -> list[dict[str, Any]]:
        """Per equal slice of the sequence: bundles and updates so far, and the slice's
        re-update rate (its updates per bundle that existed during it)."""
        rows = []
        for k in range(1, parts + 1):
            lo, hi = (k - 1) * self.n_frames // parts, k * self.n_frames // parts
            in_slice = (self.update_t >= lo) & (self.update_t < hi)
            existing = int(np.sum(self.bundle_created < hi))
            rows.append({
                "upto_frame": hi,
                "bundles": existing,
                "updates": int(np.sum(self.update_t < hi)),
                "updates_in_slice": int(in_slice.sum()),
                "updates_per_bundle_in_slice": float(in_slice.sum() / existing) if existing else 0.0,
            })
        return rows

    def updates_per_bundle(self) -> np.ndarray:
        """(B,) how many times each bundle was updated."""
        return np.bincount(self.update_bundle, minlength=self.n_bundles)[: self.n_bundles]


def replay_filter(stream: PoseStream, n_frames: Optional[int] = None, filter_cfg: Any = None) -> FilterReplay:
    """The keyframes, bundles and bundle updates ``livepose run`` would issue on ``stream``.

    The replay follows :class:`~livepose.core.scheduler.OnlineSession` (deintegrate: every
    update the filter issues is applied) step by step, as the runner drives it: at step t
    frame t arrives with its estimate issued at t, the other estimates issued at t update
    earlier frames, then keyframes, new bundles and updates are decided, with the
    scheduler's own distance functions. It skips the bundles none of whose views moved at
    a step (their decision cannot change), which makes it fast on long streams;
    tests/test_posestream_analysis.py checks it against a real session. ``filter_cfg``:
    the ``filter`` settings (default: the paper's 10 cm / 15 deg keyframes, bundles of 9,
    0.45 m threshold).
    """
    import math

    from livepose.core.scheduler.filter import FilterConfig, centre_distance, rotation_angle, view_distance

    cfg = FilterConfig.from_cfg(filter_cfg)
    n = stream.n_frames if n_frames is None else int(n_frames)
    poses = np.full((n, 4, 4), np.nan)
    valid = np.zeros(n, dtype=bool)
    by_step: dict[int, list[tuple[int, np.ndarray]]] = {}
    for t, issued in stream.events():
        if t >= n:
            break
        by_step[t] = [(f, p) for f, p in issued.items() if f < n]
    keyframes: list[int] = []
    selection_pose: Optional[np.ndarray] = None
    unbundled: list[int] = []
    views: list[list[int]] = []
    reference: list[dict[int, np.ndarray]] = []
    created: list[int] = []
    bundles_of: dict[int, list[int]] = {}  # keyframe -> bundles holding it
    pending: set[int] = set()  # bundles the cap left for a later step
    upd_t: list[int] = []
    upd_b: list[int] = []
    for t in range(n):
        issued = by_step.get(t, [])
        own = [p for f, p in issued if f == t]
        poses[t] = own[-1] if own else np.nan  # frame t arrives with its estimate issued at t (None: lost)
        valid[t] = bool(own) and bool(np.all(np.isfinite(own[-1])))
        moved_frames = set()
        for f, p in issued:
            if f != t:
                poses[f] = p
                valid[f] = bool(np.all(np.isfinite(p)))
                moved_frames.add(f)
        # keyframes: the session's rule, on the current estimates
        if valid[t]:
            is_key = True
            if keyframes:
                ref = poses[keyframes[-1]] if valid[keyframes[-1]] else selection_pose
                is_key = centre_distance(ref, poses[t]) >= cfg.keyframe_translation_m or math.degrees(rotation_angle(ref, poses[t])) >= cfg.keyframe_rotation_deg
            if is_key:
                keyframes.append(t)
                selection_pose = poses[t].copy()
                unbundled.append(t)
        new_now: set[int] = set()
        while len(unbundled) >= cfg.bundle_size:
            chunk, unbundled = unbundled[: cfg.bundle_size], unbundled[cfg.bundle_size:]
            b = len(views)
            views.append(chunk)
            reference.append({v: poses[v].copy() for v in chunk if valid[v]})
            created.append(t)
            new_now.add(b)
            for v in chunk:
                bundles_of.setdefault(v, []).append(b)
        touched = set(pending)
        for f in moved_frames:
            touched.update(bundles_of.get(f, ()))
        candidates = []
        for b in sorted(touched - new_now):
            distance, changed = 0.0, False
            for v in views[b]:
                ref = reference[b].get(v)
                if ref is not None:
                    if not valid[v]:
                        changed = True  # lost since
                    else:
                        distance += view_distance(ref, poses[v], cfg.rotation_weight_m_per_rad)
                elif valid[v]:
                    changed = True  # regained
            if (distance > 0.0 and distance >= cfg.update_threshold_m) or changed:
                candidates.append((distance, b))
        candidates.sort(key=lambda c: (-c[0], c[1]))
        cap = cfg.max_updates_per_step
        chosen = candidates if cap is None else candidates[:cap]
        pending = {b for _, b in candidates[len(chosen):]}
        for _, b in chosen:
            reference[b] = {v: poses[v].copy() for v in views[b] if valid[v]}
            upd_t.append(t)
            upd_b.append(b)
    return FilterReplay(
        n_frames=n,
        keyframes=keyframes,
        bundle_created=np.asarray(created, dtype=np.int64),
        update_t=np.asarray(upd_t, dtype=np.int64),
        update_bundle=np.asarray(upd_b, dtype=np.int64),
        meta={"filter": cfg.to_dict()},
    )
