"""A SLAM pose-stream simulator: from ground-truth poses to the stream a real-time SLAM
system (BundleFusion-like) would emit, in the LivePose format.

Every estimate is E_f = o_f e_f G_f j_f (G_f the ground truth, 4x4 camera-to-world):
a world-frame drift error e_f, an episode error o_f and a camera-frame jitter j_f. Every
random draw comes from one seeded generator, so a stream is a pure function of the
ground truth, the preset and the seed.

* **Tracking drift**: a random walk on SE(3) with a bias, driven by motion: each frame
  adds an increment proportional to its path step in metres (translation plus
  ``rot_weight_m_per_rad`` per radian of turning) times a smooth log-normal
  tracking-quality factor, so pauses add nothing and larger scenes drift more. Rotation
  drift acts about the current camera centre, mostly about "up". The walk reverts to
  zero over ``drift_relax_m`` of path: re-registration against the map bounds it.
* **Local refinement** at ``refine_hz`` (about 3 Hz): the frames of the last
  ``refine_window_s`` are re-issued with part of their jitter removed (local bundle
  adjustment): small updates of recent frames.
* **Loop closure**: when the camera comes back within ``loop_radius_m`` of an earlier
  frame, looking the same way (``loop_angle_deg``), after ``loop_min_path_m`` of path,
  the current error is made consistent with the old frame's and the correction is
  spread over the loop in proportion to the path travelled (pose-graph style); every
  frame of the loop is re-issued.
* **Episodes** (their number follows the video's duration): *lost tracking* (frames
  issued as non-finite; on relocalisation they are re-estimated with a relocalisation
  error that stays until the track is re-registered ``reloc_fix_s`` later) and *slips*
  (an error of about ``slip_m`` builds up, holds, and is removed when the track is
  re-registered); the affected frames are re-issued at each step.
* **Global optimisation** at the last frame: every frame is re-issued close to the
  ground truth (``final_residual_m``).

Errors use the decoupled SE(3) parameterisation (rotation vector about a centre, then a
translation), accurate for the small errors involved. See docs/data.md for the presets
and the statistics they give.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping, Optional

import numpy as np
from scipy.spatial.transform import Rotation

from livepose.core.errors import ConfigError
from livepose.core.posestream.ops import lost_pose, sort_stream
from livepose.core.posestream.stream import PoseStream


@dataclass(frozen=True)
class SimulatorParams:
    """Knobs of the simulator; the presets below fix them (see docs/data.md)."""

    # drift: a random walk with bias, per metre of path (turning counts as path too)
    drift_bias_m_per_m: float = 0.03
    drift_walk_m_per_sqrt_m: float = 0.12
    drift_rot_bias_deg_per_m: float = 0.1
    drift_rot_walk_deg_per_sqrt_m: float = 0.3
    drift_relax_m: float = 0.7  # the map pulls tracking back: drift forgets over this much path
    quality_sigma: float = 0.3  # tracking quality varies: log-normal drift-rate multiplier ...
    quality_time_s: float = 2.0  # ... that changes over about this long
    rot_weight_m_per_rad: float = 0.3  # how much turning on the spot counts as path
    jitter_trans_m: float = 0.01
    jitter_rot_deg: float = 0.3
    # local refinement
    refine_hz: float = 3.0
    refine_window_s: float = 1.0
    refine_gain: float = 0.5
    # loop closure
    loop_radius_m: float = 0.6
    loop_angle_deg: float = 40.0
    loop_min_gap_s: float = 1.0
    loop_min_path_m: float = 3.0
    loop_cooldown_s: float = 2.0
    loop_residual_m: float = 0.03
    # lost tracking
    lost_per_min: float = 4.0  # stretches per minute of video (at least one when > 0)
    lost_min_s: float = 0.2
    lost_max_s: float = 0.5
    reloc_jump_m: float = 3.0  # median relocalisation error (log-normal)
    reloc_jump_rot_deg: float = 5.0
    reloc_fix_s: float = 0.3  # until the relocalised track is re-registered against the map
    # tracking slips (fast motion, blur, few features): the error runs away, then the track
    # is re-registered against the map and the slipped frames are re-issued
    slip_per_min: float = 10.0
    slip_m: float = 1.0  # median size of the error a slip builds up (log-normal)
    slip_rot_deg: float = 2.0
    slip_ramp_s: float = 1.0
    slip_hold_s: float = 0.5
    # global optimisation
    final_residual_m: float = 0.005
    final_residual_rot_deg: float = 0.1


PRESETS: dict[str, SimulatorParams] = {
    # calibrated on the synthetic default scene and the hololens sample: see docs/data.md
    "scannet_like": SimulatorParams(),
    # a good tracker: a few centimetres of drift, no lost tracking, rare small slips
    "mild": SimulatorParams(
        drift_bias_m_per_m=0.01, drift_walk_m_per_sqrt_m=0.03, drift_rot_walk_deg_per_sqrt_m=0.1,
        jitter_trans_m=0.004, jitter_rot_deg=0.1, lost_per_min=0.0, slip_per_min=3.0, slip_m=0.25, slip_rot_deg=0.5,
    ),
    # a struggling tracker: more drift, frequent slips and relocalisations, larger errors
    "severe": SimulatorParams(
        drift_bias_m_per_m=0.06, drift_walk_m_per_sqrt_m=0.25, drift_rot_walk_deg_per_sqrt_m=0.6, drift_relax_m=1.5,
        jitter_trans_m=0.02, jitter_rot_deg=0.6, lost_per_min=9.0, lost_max_s=1.0, reloc_jump_m=3.5, reloc_jump_rot_deg=10.0,
        slip_per_min=14.0, slip_m=1.6, slip_rot_deg=4.0,
    ),
}


def params_from_config(cfg: Optional[Mapping[str, Any]]) -> SimulatorParams:
    """``posestream.preset`` plus any per-field overrides under ``posestream.params``."""
    from livepose.core.datasets.io import plain_config

    c = plain_config(cfg)
    preset = str(c.get("preset") or "scannet_like")
    if preset not in PRESETS:
        raise ConfigError(f"posestream.preset={preset!r} is unknown; presets: {', '.join(PRESETS)}")
    base = asdict(PRESETS[preset])
    overrides = c.get("params") or {}
    names = {f.name for f in fields(SimulatorParams)}
    for key, value in overrides.items():
        if key not in names:
            raise ConfigError(f"posestream.params.{key} is not a simulator parameter; known: {sorted(names)}")
        try:
            base[key] = float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"posestream.params.{key} must be a number, got {value!r}") from None
    return SimulatorParams(**base)


# ----------------------------------------------------------------------------- small SE(3) helpers


def _err(rotvec: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """4x4 world-frame error transform from a rotation vector and a translation."""
    e = np.eye(4)
    e[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    e[:3, 3] = trans
    return e


def _about(centre: np.ndarray, rotvec: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """Rotation ``rotvec`` about ``centre`` followed by ``trans`` (world frame)."""
    e = _err(rotvec, trans)
    e[:3, 3] += centre - e[:3, :3] @ centre
    return e


def _log(e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return Rotation.from_matrix(e[:3, :3]).as_rotvec(), e[:3, 3].copy()


def _scaled(e: np.ndarray, w: float, centre: np.ndarray) -> np.ndarray:
    """The fraction ``w`` of correction ``e``, taken about ``centre`` (decoupled interpolation)."""
    rv = Rotation.from_matrix(e[:3, :3]).as_rotvec()
    t_about = e[:3, 3] - (centre - e[:3, :3] @ centre)  # translation once the rotation is about centre
    return _about(centre, w * rv, w * t_about)


# ----------------------------------------------------------------------------- the simulator


class _Emitter:
    """Collects (issued, frame, pose) triples."""

    def __init__(self) -> None:
        self.issued: list[int] = []
        self.frame: list[int] = []
        self.poses: list[np.ndarray] = []

    def emit(self, t: int, f: int, pose: np.ndarray) -> None:
        self.issued.append(t)
        self.frame.append(f)
        self.poses.append(pose)


def simulate_stream(gt_poses: np.ndarray, params: SimulatorParams | str = "scannet_like", seed: int = 0, fps: float = 30.0) -> PoseStream:
    """The pose stream a SLAM system would emit while tracking ``gt_poses``.

    Args:
        gt_poses: (N, 4, 4) ground-truth camera-to-world (metres, OpenCV axes); frames
            without ground truth (non-finite) are issued as lost and never updated.
        params: a preset name or :class:`SimulatorParams`.
        seed: the stream is a deterministic function of (gt_poses, params, seed).
        fps: frame rate, to turn the preset's seconds into frames.

    Returns:
        A :class:`PoseStream` where frame f's first estimate is issued at t = f.
    """
    p = PRESETS[params] if isinstance(params, str) else params
    G = np.asarray(gt_poses, dtype=np.float64)
    N = G.shape[0]
    rng = np.random.default_rng([int(seed), 1729])
    has_gt = np.isfinite(G).all(axis=(1, 2))
    centres = np.where(has_gt[:, None], G[:, :3, 3], np.nan)
    axes = np.where(has_gt[:, None], G[:, :3, 2], np.nan)

    # path length of every frame step: translation + weighted rotation
    step = np.zeros(N)
    for f in range(1, N):
        if has_gt[f] and has_gt[f - 1]:
            dR = G[f - 1, :3, :3].T @ G[f, :3, :3]
            ang = np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))
            step[f] = np.linalg.norm(centres[f] - centres[f - 1]) + p.rot_weight_m_per_rad * ang
    path_total = float(step.sum())
    path_len = np.cumsum(step)

    # random-walk directions: a fixed bias direction per sequence, plus white noise
    # gravity keeps roll and pitch honest: rotation drift and jumps are mostly about "up"
    # (estimated as minus the mean camera y axis, OpenCV y points down)
    down = np.nanmean(G[has_gt, :3, 1], axis=0) if has_gt.any() else np.array([0.0, 1.0, 0.0])
    up = -down / max(np.linalg.norm(down), 1e-9)

    def about_up(v: np.ndarray, vertical: float) -> np.ndarray:
        """Scale the component of ``v`` along "up" by ``vertical``."""
        return v + (vertical - 1.0) * (v @ up) * up

    bias_t = about_up(rng.normal(size=3), 0.3)  # mostly horizontal
    bias_t /= np.linalg.norm(bias_t)
    bias_r = about_up(rng.normal(size=3), 3.0)  # mostly yaw
    bias_r /= np.linalg.norm(bias_r)

    # episodes (lost stretches, slips), one per equal slice of the sequence away from its
    # ends, in random order: their count follows the duration, so short sequences get
    # their share and the statistics do not hinge on a lucky draw
    minutes = N / fps / 60.0
    fix_frames = max(1, int(round(p.reloc_fix_s * fps)))
    kinds: list[str] = []
    for kind, rate in (("lost", p.lost_per_min), ("slip", p.slip_per_min)):
        if rate > 0:
            kinds += [kind] * max(1, int(round(rate * minutes)))
    kinds = [kinds[k] for k in rng.permutation(len(kinds))]
    lost = ~has_gt.copy()
    episodes: list[dict] = []
    for k, kind in enumerate(kinds):
        lo = int(N * (0.08 + 0.84 * k / len(kinds)))
        hi = int(N * (0.08 + 0.84 * (k + 1) / len(kinds)))
        if kind == "lost":
            ramp = max(1, int(round(rng.uniform(p.lost_min_s, p.lost_max_s) * fps)))
            hold = fix_frames
        else:
            ramp = max(1, int(round(p.slip_ramp_s * fps * rng.uniform(0.7, 1.3))))
            hold = max(1, int(round(p.slip_hold_s * fps * rng.uniform(0.7, 1.3))))
        if hi - lo <= ramp + hold + 1:
            continue
        start = int(rng.integers(lo, hi - ramp - hold))
        if start + ramp + hold >= N - 1:
            continue
        ep = {"kind": kind, "start": start, "end": start + ramp, "fix": start + ramp + hold}
        if kind == "lost":
            lost[start:start + ramp] = True
        episodes.append(ep)
    episode_at = np.full(N, -1)
    for k, ep in enumerate(episodes):
        episode_at[ep["start"]:ep["fix"]] = k

    # tracking quality (texture, motion blur): a smooth log-normal multiplier of the drift rate
    quality = np.ones(N)
    if p.quality_sigma > 0:
        a = np.exp(-1.0 / max(p.quality_time_s * fps, 1e-9))
        z = rng.normal()
        for f in range(N):
            z = a * z + np.sqrt(1 - a * a) * rng.normal() if f else z
            quality[f] = np.exp(p.quality_sigma * z - 0.5 * p.quality_sigma**2)

    refine_every = max(1, int(round(fps / p.refine_hz)))
    window = max(1, int(round(p.refine_window_s * fps)))
    min_gap = int(round(p.loop_min_gap_s * fps))
    cooldown = int(round(p.loop_cooldown_s * fps))
    cos_loop = np.cos(np.deg2rad(p.loop_angle_deg))

    drift = np.eye(4)  # current world-frame tracking error
    err = np.full((N, 4, 4), np.nan)  # current world-frame error of every frame's estimate
    jitter = np.zeros((N, 6))  # camera-frame jitter (rotvec, trans) of every frame's estimate
    out = _Emitter()
    last_loop = -(10**9)
    loops: list[tuple[int, int]] = []
    offsets = np.tile(np.eye(4), (N, 1, 1))  # episode error of each frame's estimate, on top of the drift

    def estimate(f: int) -> np.ndarray:
        jit = _err(jitter[f, :3], jitter[f, 3:])
        return err[f] @ G[f] @ jit

    for t in range(N):
        # ---- tracking estimate of frame t
        if has_gt[t] and t > 0:
            noise_t = rng.normal(size=3)
            noise_r = rng.normal(size=3)
            s = step[t] * quality[t]
            dtrans = (p.drift_bias_m_per_m * s) * bias_t + p.drift_walk_m_per_sqrt_m * np.sqrt(s) * about_up(noise_t, 0.3)
            drot = np.deg2rad(p.drift_rot_bias_deg_per_m * s) * bias_r + np.deg2rad(p.drift_rot_walk_deg_per_sqrt_m) * np.sqrt(s) * about_up(noise_r, 3.0) / 3.0
            cur_centre = drift[:3, :3] @ centres[t] + drift[:3, 3]
            if p.drift_relax_m > 0:  # mean reversion (Ornstein-Uhlenbeck on the error)
                drift = _scaled(drift, max(0.0, 1.0 - step[t] / p.drift_relax_m), centres[t])
                cur_centre = drift[:3, :3] @ centres[t] + drift[:3, 3]
            drift = _about(cur_centre, drot, dtrans) @ drift
        k_ep = int(episode_at[t])
        if k_ep >= 0 and t == episodes[k_ep]["start"]:  # an episode starts: draw its error
            ep = episodes[k_ep]
            direction = about_up(rng.normal(size=3), 0.3)
            direction /= np.linalg.norm(direction)
            if ep["kind"] == "lost":
                size, rot = p.reloc_jump_m * rng.lognormal(0.0, 0.15), p.reloc_jump_rot_deg
            else:
                size, rot = p.slip_m * rng.lognormal(0.0, 0.25), p.slip_rot_deg
            ep["rotvec"] = np.deg2rad(rot) * about_up(rng.normal(size=3), 3.0) / 3.0
            ep["trans"] = size * direction
            ep["centre"] = centres[t].copy()
        if k_ep >= 0 and t < episodes[k_ep]["fix"]:
            ep = episodes[k_ep]
            # lost: the jump is there when tracking resumes; slip: the error grows over the ramp
            ramp = 1.0 if ep["kind"] == "lost" else min(1.0, (t - ep["start"] + 1) / (ep["end"] - ep["start"]))
            offset = _about(ep["centre"], ramp * ep["rotvec"], ramp * ep["trans"])
        else:
            offset = np.eye(4)
        offsets[t] = offset
        # frame t's own estimate is emitted last (after this step's corrections);
        # every other estimate issued at t refers to an earlier frame
        if has_gt[t] and not lost[t]:
            err[t] = offset @ drift
            jitter[t, :3] = np.deg2rad(p.jitter_rot_deg) * rng.normal(size=3) / np.sqrt(3)
            jitter[t, 3:] = p.jitter_trans_m * rng.normal(size=3) / np.sqrt(3)
        if k_ep >= 0 and episodes[k_ep]["kind"] == "lost" and t == episodes[k_ep]["end"]:
            # relocalised: the lost frames are re-estimated (with the relocalisation error)
            for f in range(episodes[k_ep]["start"], t):
                if has_gt[f]:
                    lost[f] = False
                    offsets[f] = offset
                    err[f] = offset @ drift
                    jitter[f] = 0.0
                    out.emit(t, f, estimate(f))
        # ---- the track is re-registered against the map: the episode's error is undone
        for ep in episodes:
            if ep["fix"] == t:
                for f in range(ep["start"], t + 1):
                    if has_gt[f] and not lost[f]:
                        err[f] = np.linalg.inv(offsets[f]) @ err[f]
                        offsets[f] = np.eye(4)
                        if f < t:
                            out.emit(t, f, estimate(f))

        # ---- loop closure
        # (no loop detection while the track is mis-registered after a relocalisation)
        mis_registered = k_ep >= 0 and t < episodes[k_ep]["fix"]
        if has_gt[t] and not lost[t] and not mis_registered and t - last_loop >= cooldown and t >= min_gap:
            cand = np.arange(0, t - min_gap + 1)
            ok = (
                ~lost[cand]
                & has_gt[cand]
                & (path_len[t] - path_len[cand] >= p.loop_min_path_m)
                & (np.linalg.norm(centres[cand] - centres[t], axis=1) < p.loop_radius_m)
                & (axes[cand] @ axes[t] > cos_loop)
            )
            if ok.any():
                i = int(cand[np.flatnonzero(ok)[0]])
                residual = _err(np.deg2rad(0.2) * rng.normal(size=3) / np.sqrt(3), p.loop_residual_m * rng.normal(size=3) / np.sqrt(3))
                target = residual @ err[i]
                correction = target @ np.linalg.inv(err[t])
                span = max(path_len[t] - path_len[i], 1e-9)
                centre_t = err[t][:3, :3] @ centres[t] + err[t][:3, 3]
                for f in range(i + 1, t + 1):
                    if has_gt[f] and not lost[f]:
                        w = (path_len[f] - path_len[i]) / span
                        err[f] = _scaled(correction, w, centre_t) @ err[f]
                        if f < t:
                            out.emit(t, f, estimate(f))
                drift = err[t].copy()  # tracking continues from the corrected pose
                last_loop = t
                loops.append((i, t))

        # ---- local refinement of the recent frames
        if t % refine_every == refine_every - 1 and t < N - 1:
            for f in range(max(0, t - window + 1), t):
                if has_gt[f] and not lost[f]:
                    jitter[f] *= 1.0 - p.refine_gain
                    jitter[f] += np.concatenate([np.deg2rad(0.02) * rng.normal(size=3), 0.001 * rng.normal(size=3)]) / np.sqrt(3)
                    out.emit(t, f, estimate(f))

        # ---- global optimisation at the last frame: every frame close to ground truth
        if t == N - 1:
            for f in range(0, N):
                if has_gt[f] and not lost[f]:
                    err[f] = _err(
                        np.deg2rad(p.final_residual_rot_deg) * rng.normal(size=3) / np.sqrt(3),
                        p.final_residual_m * rng.normal(size=3) / np.sqrt(3),
                    )
                    jitter[f] = 0.0
                    if f < t:
                        out.emit(t, f, estimate(f))

        out.emit(t, t, estimate(t) if has_gt[t] and not lost[t] else lost_pose())

    meta = {
        "name": "simulated",
        "seed": int(seed),
        "path_m": float(path_total),
        "loop_closures": loops,
        "lost_stretches": [(e["start"], e["end"]) for e in episodes if e["kind"] == "lost"],
        "slips": [(e["start"], e["end"], e["fix"]) for e in episodes if e["kind"] == "slip"],
    }
    return sort_stream(np.array(out.issued), np.array(out.frame), np.array(out.poses).reshape(-1, 4, 4), meta)
