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


class StreamSimulator:
    """One simulated SLAM run over ``gt_poses``: a method per phase of the system's life.

    The set-up phases (geometry of the path, drift directions, episodes, tracking quality)
    run in the constructor; :meth:`run` then walks the frames and, at every time step,
    tracks the new frame, applies the episodes, re-registers, closes loops, refines
    locally and, at the last frame, optimises globally. Every random draw comes from one
    generator in a fixed order, so the stream is a pure function of the inputs.
    """

    def __init__(self, gt_poses: np.ndarray, params: SimulatorParams | str = "scannet_like", seed: int = 0, fps: float = 30.0) -> None:
        self.p = PRESETS[params] if isinstance(params, str) else params
        self.G = np.asarray(gt_poses, dtype=np.float64)
        self.N = int(self.G.shape[0])
        self.seed = int(seed)
        self.fps = float(fps)
        self.rng = np.random.default_rng([int(seed), 1729])
        self._path_geometry()
        self._draw_drift_directions()
        self._plan_episodes()
        self._draw_tracking_quality()
        p, fps = self.p, self.fps
        self.refine_every = max(1, int(round(fps / p.refine_hz)))
        self.window = max(1, int(round(p.refine_window_s * fps)))
        self.min_gap = int(round(p.loop_min_gap_s * fps))
        self.cooldown = int(round(p.loop_cooldown_s * fps))
        self.cos_loop = np.cos(np.deg2rad(p.loop_angle_deg))
        N = self.N
        self.drift = np.eye(4)  # current world-frame tracking error
        self.err = np.full((N, 4, 4), np.nan)  # current world-frame error of every frame's estimate
        self.jitter = np.zeros((N, 6))  # camera-frame jitter (rotvec, trans) of every frame's estimate
        self.offsets = np.tile(np.eye(4), (N, 1, 1))  # episode error of each frame's estimate, on top of the drift
        self.out = _Emitter()
        self.last_loop = -(10**9)
        self.loops: list[tuple[int, int]] = []

    # ------------------------------------------------------------------ set-up phases

    def _path_geometry(self) -> None:
        """Path length of every frame step (translation + weighted rotation) and "up"."""
        G, N, p = self.G, self.N, self.p
        self.has_gt = np.isfinite(G).all(axis=(1, 2))
        self.centres = np.where(self.has_gt[:, None], G[:, :3, 3], np.nan)
        self.axes = np.where(self.has_gt[:, None], G[:, :3, 2], np.nan)
        step = np.zeros(N)
        for f in range(1, N):
            if self.has_gt[f] and self.has_gt[f - 1]:
                dR = G[f - 1, :3, :3].T @ G[f, :3, :3]
                ang = np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))
                step[f] = np.linalg.norm(self.centres[f] - self.centres[f - 1]) + p.rot_weight_m_per_rad * ang
        self.step = step
        self.path_total = float(step.sum())
        self.path_len = np.cumsum(step)
        # gravity keeps roll and pitch honest: rotation drift and jumps are mostly about "up"
        # (estimated as minus the mean camera y axis, OpenCV y points down)
        down = np.nanmean(G[self.has_gt, :3, 1], axis=0) if self.has_gt.any() else np.array([0.0, 1.0, 0.0])
        self.up = -down / max(np.linalg.norm(down), 1e-9)

    def _about_up(self, v: np.ndarray, vertical: float) -> np.ndarray:
        """Scale the component of ``v`` along "up" by ``vertical``."""
        return v + (vertical - 1.0) * (v @ self.up) * self.up

    def _draw_drift_directions(self) -> None:
        """A fixed bias direction per sequence: mostly horizontal translation, mostly yaw."""
        rng = self.rng
        bias_t = self._about_up(rng.normal(size=3), 0.3)
        self.bias_t = bias_t / np.linalg.norm(bias_t)
        bias_r = self._about_up(rng.normal(size=3), 3.0)
        self.bias_r = bias_r / np.linalg.norm(bias_r)

    def _plan_episodes(self) -> None:
        """Lost stretches and slips, one per equal slice of the sequence away from its ends.

        Their count follows the duration, in random order, so short sequences get their
        share and the statistics do not hinge on a lucky draw.
        """
        p, N, fps, rng = self.p, self.N, self.fps, self.rng
        minutes = N / fps / 60.0
        fix_frames = max(1, int(round(p.reloc_fix_s * fps)))
        kinds: list[str] = []
        for kind, rate in (("lost", p.lost_per_min), ("slip", p.slip_per_min)):
            if rate > 0:
                kinds += [kind] * max(1, int(round(rate * minutes)))
        kinds = [kinds[k] for k in rng.permutation(len(kinds))]
        self.lost = ~self.has_gt.copy()
        self.episodes: list[dict] = []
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
                self.lost[start:start + ramp] = True
            self.episodes.append(ep)
        self.episode_at = np.full(N, -1)
        for k, ep in enumerate(self.episodes):
            self.episode_at[ep["start"]:ep["fix"]] = k

    def _draw_tracking_quality(self) -> None:
        """Texture, motion blur: a smooth log-normal multiplier of the drift rate."""
        p, N, rng = self.p, self.N, self.rng
        self.quality = np.ones(N)
        if p.quality_sigma > 0:
            a = np.exp(-1.0 / max(p.quality_time_s * self.fps, 1e-9))
            z = rng.normal()
            for f in range(N):
                z = a * z + np.sqrt(1 - a * a) * rng.normal() if f else z
                self.quality[f] = np.exp(p.quality_sigma * z - 0.5 * p.quality_sigma**2)

    # ------------------------------------------------------------------ per-step phases

    def _estimate(self, f: int) -> np.ndarray:
        jit = _err(self.jitter[f, :3], self.jitter[f, 3:])
        return self.err[f] @ self.G[f] @ jit

    def _track(self, t: int) -> None:
        """Tracking drift: a biased, mean-reverting random walk driven by the path step."""
        if not (self.has_gt[t] and t > 0):
            return
        p, rng = self.p, self.rng
        noise_t = rng.normal(size=3)
        noise_r = rng.normal(size=3)
        s = self.step[t] * self.quality[t]
        dtrans = (p.drift_bias_m_per_m * s) * self.bias_t + p.drift_walk_m_per_sqrt_m * np.sqrt(s) * self._about_up(noise_t, 0.3)
        drot = np.deg2rad(p.drift_rot_bias_deg_per_m * s) * self.bias_r + np.deg2rad(p.drift_rot_walk_deg_per_sqrt_m) * np.sqrt(s) * self._about_up(noise_r, 3.0) / 3.0
        drift = self.drift
        cur_centre = drift[:3, :3] @ self.centres[t] + drift[:3, 3]
        if p.drift_relax_m > 0:  # mean reversion (Ornstein-Uhlenbeck on the error)
            drift = _scaled(drift, max(0.0, 1.0 - self.step[t] / p.drift_relax_m), self.centres[t])
            cur_centre = drift[:3, :3] @ self.centres[t] + drift[:3, 3]
        self.drift = _about(cur_centre, drot, dtrans) @ drift

    def _episode_offset(self, t: int) -> np.ndarray:
        """The episode error at t (identity outside episodes); its size is drawn when it starts."""
        p, rng = self.p, self.rng
        k_ep = int(self.episode_at[t])
        if k_ep >= 0 and t == self.episodes[k_ep]["start"]:
            ep = self.episodes[k_ep]
            direction = self._about_up(rng.normal(size=3), 0.3)
            direction /= np.linalg.norm(direction)
            if ep["kind"] == "lost":
                size, rot = p.reloc_jump_m * rng.lognormal(0.0, 0.15), p.reloc_jump_rot_deg
            else:
                size, rot = p.slip_m * rng.lognormal(0.0, 0.25), p.slip_rot_deg
            ep["rotvec"] = np.deg2rad(rot) * self._about_up(rng.normal(size=3), 3.0) / 3.0
            ep["trans"] = size * direction
            ep["centre"] = self.centres[t].copy()
        if k_ep >= 0 and t < self.episodes[k_ep]["fix"]:
            ep = self.episodes[k_ep]
            # lost: the jump is there when tracking resumes; slip: the error grows over the ramp
            ramp = 1.0 if ep["kind"] == "lost" else min(1.0, (t - ep["start"] + 1) / (ep["end"] - ep["start"]))
            return _about(ep["centre"], ramp * ep["rotvec"], ramp * ep["trans"])
        return np.eye(4)

    def _estimate_new_frame(self, t: int, offset: np.ndarray) -> None:
        """Frame t's tracking estimate: drift, episode error and jitter (issued last, at t)."""
        p, rng = self.p, self.rng
        self.offsets[t] = offset
        if self.has_gt[t] and not self.lost[t]:
            self.err[t] = offset @ self.drift
            self.jitter[t, :3] = np.deg2rad(p.jitter_rot_deg) * rng.normal(size=3) / np.sqrt(3)
            self.jitter[t, 3:] = p.jitter_trans_m * rng.normal(size=3) / np.sqrt(3)

    def _relocalise(self, t: int, offset: np.ndarray) -> None:
        """At the end of a lost stretch the lost frames are re-estimated, with the relocalisation error."""
        k_ep = int(self.episode_at[t])
        if not (k_ep >= 0 and self.episodes[k_ep]["kind"] == "lost" and t == self.episodes[k_ep]["end"]):
            return
        for f in range(self.episodes[k_ep]["start"], t):
            if self.has_gt[f]:
                self.lost[f] = False
                self.offsets[f] = offset
                self.err[f] = offset @ self.drift
                self.jitter[f] = 0.0
                self.out.emit(t, f, self._estimate(f))

    def _reregister(self, t: int) -> None:
        """The track is re-registered against the map: the episode's error is undone and re-issued."""
        for ep in self.episodes:
            if ep["fix"] == t:
                for f in range(ep["start"], t + 1):
                    if self.has_gt[f] and not self.lost[f]:
                        self.err[f] = np.linalg.inv(self.offsets[f]) @ self.err[f]
                        self.offsets[f] = np.eye(4)
                        if f < t:
                            self.out.emit(t, f, self._estimate(f))

    def _close_loop(self, t: int) -> None:
        """Back at an earlier place: the error is made consistent with it, spread over the loop."""
        p, rng, err = self.p, self.rng, self.err
        k_ep = int(self.episode_at[t])
        # no loop detection while the track is mis-registered after a relocalisation
        mis_registered = k_ep >= 0 and t < self.episodes[k_ep]["fix"]
        if not (self.has_gt[t] and not self.lost[t] and not mis_registered and t - self.last_loop >= self.cooldown and t >= self.min_gap):
            return
        cand = np.arange(0, t - self.min_gap + 1)
        ok = (
            ~self.lost[cand]
            & self.has_gt[cand]
            & (self.path_len[t] - self.path_len[cand] >= p.loop_min_path_m)
            & (np.linalg.norm(self.centres[cand] - self.centres[t], axis=1) < p.loop_radius_m)
            & (self.axes[cand] @ self.axes[t] > self.cos_loop)
        )
        if not ok.any():
            return
        i = int(cand[np.flatnonzero(ok)[0]])
        residual = _err(np.deg2rad(0.2) * rng.normal(size=3) / np.sqrt(3), p.loop_residual_m * rng.normal(size=3) / np.sqrt(3))
        target = residual @ err[i]
        correction = target @ np.linalg.inv(err[t])
        span = max(self.path_len[t] - self.path_len[i], 1e-9)
        centre_t = err[t][:3, :3] @ self.centres[t] + err[t][:3, 3]
        for f in range(i + 1, t + 1):
            if self.has_gt[f] and not self.lost[f]:
                w = (self.path_len[f] - self.path_len[i]) / span
                err[f] = _scaled(correction, w, centre_t) @ err[f]
                if f < t:
                    self.out.emit(t, f, self._estimate(f))
        self.drift = err[t].copy()  # tracking continues from the corrected pose
        self.last_loop = t
        self.loops.append((i, t))

    def _refine_locally(self, t: int) -> None:
        """Local bundle adjustment at refine_hz: the recent frames lose part of their jitter."""
        p, rng = self.p, self.rng
        if not (t % self.refine_every == self.refine_every - 1 and t < self.N - 1):
            return
        for f in range(max(0, t - self.window + 1), t):
            if self.has_gt[f] and not self.lost[f]:
                self.jitter[f] *= 1.0 - p.refine_gain
                self.jitter[f] += np.concatenate([np.deg2rad(0.02) * rng.normal(size=3), 0.001 * rng.normal(size=3)]) / np.sqrt(3)
                self.out.emit(t, f, self._estimate(f))

    def _optimise_globally(self, t: int) -> None:
        """At the last frame every frame is re-issued close to its ground truth."""
        p, rng = self.p, self.rng
        if t != self.N - 1:
            return
        for f in range(0, self.N):
            if self.has_gt[f] and not self.lost[f]:
                self.err[f] = _err(
                    np.deg2rad(p.final_residual_rot_deg) * rng.normal(size=3) / np.sqrt(3),
                    p.final_residual_m * rng.normal(size=3) / np.sqrt(3),
                )
                self.jitter[f] = 0.0
                if f < t:
                    self.out.emit(t, f, self._estimate(f))

    # ------------------------------------------------------------------ the run

    def run(self) -> PoseStream:
        """Walk the frames; frame t's own estimate is the last one issued at t."""
        for t in range(self.N):
            self._track(t)
            offset = self._episode_offset(t)
            self._estimate_new_frame(t, offset)
            self._relocalise(t, offset)
            self._reregister(t)
            self._close_loop(t)
            self._refine_locally(t)
            self._optimise_globally(t)
            self.out.emit(t, t, self._estimate(t) if self.has_gt[t] and not self.lost[t] else lost_pose())
        meta = {
            "name": "simulated",
            "seed": self.seed,
            "path_m": self.path_total,
            "loop_closures": self.loops,
            "lost_stretches": [(e["start"], e["end"]) for e in self.episodes if e["kind"] == "lost"],
            "slips": [(e["start"], e["end"], e["fix"]) for e in self.episodes if e["kind"] == "slip"],
        }
        out = self.out
        return sort_stream(np.array(out.issued), np.array(out.frame), np.array(out.poses).reshape(-1, 4, 4), meta)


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
    return StreamSimulator(gt_poses, params, seed=seed, fps=fps).run()
