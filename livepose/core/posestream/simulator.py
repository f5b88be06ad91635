"""A SLAM pose-stream simulator: from ground-truth poses to the stream a real-time SLAM
system (BundleFusion-like) would emit, in the LivePose format.

Every estimate is E_f = e_f G_f j_f (G_f the ground truth, 4x4 camera-to-world): a
world-frame error e_f (odometry drift, times an episode's error while one is active)
and a camera-frame tracking noise j_f. The simulation has the two halves of a real
system, each error a documented parameter (:class:`SimulatorParams`, docs/data.md):

Front-end, every frame (the tracking estimate, issued at t = f):

* **Odometry drift**: a random walk on the relative motion. Each frame step adds an
  error proportional to the path it travelled (metres, plus ``rot_weight_m_per_rad``
  per radian turned): a bias (a fixed direction per sequence) plus white noise whose
  variance grows with the path (RMS ``drift_walk_m_per_sqrt_m`` after 1 m), scaled by
  a smooth log-normal tracking-quality factor. Rotation drift (mostly yaw) acts about
  the current camera centre, so it bends the path that follows. Pauses add nothing; the
  increments are sub-millimetre to millimetres per frame, so the track is smooth.
* **Tracking noise**: a small independent camera-frame error per frame
  (``jitter_trans_m`` RMS), the level of real RGB-D odometry's frame-to-frame error.
* **Episodes**, their number following the video's duration, one per equal slice of
  it, their sizes stratified over a log-normal: *lost tracking* (frames issued as
  non-finite, then a relocalisation with an error of about ``reloc_jump_m``) and *slips*
  (the tracker jumps to a wrong alignment, about ``slip_m`` off); both hold until the
  back-end re-registers the track.

Back-end, at ``refine_hz`` (BundleFusion optimises globally once per chunk of ~10 frames,
so the LivePose streams carry update bundles at about 3 Hz); every correction of a tick
is issued as one event, each frame once:

* **Local refinement**: the frames of the last ``refine_window_s`` lose part of their
  tracking noise (intra-chunk bundle adjustment).
* **Relocalisation / re-registration**: the lost frames are re-estimated at the first
  tick after tracking resumed; an episode's error is removed ``reloc_fix_s`` /
  ``slip_hold_s`` later and every affected frame is re-issued.
* **Loop closure**: back within ``loop_radius_m`` of a frame at least ``loop_min_path_m``
  of path earlier, looking the same way, the current error is made consistent with that
  frame's (plus a ``loop_residual_m`` residual); the correction is spread, in proportion
  to the path, over the frames since the last closure (the part of the trajectory no
  constraint held yet, as a pose graph would). Frames a closure already tied to the map
  stay, so revisiting a mapped room corrects only the little drift since the last
  revisit: corrections land on recent chunks and loop regions and do not re-touch the
  whole history.

There is no special pass at the end: as in BundleFusion, a frame's last estimate is
what the online optimisation holds when the sequence stops (the paper measures 5 cm
mean error of those against ScanNet's offline poses), drift not closed by a loop stays.

Every random draw comes from one generator seeded with ``seed``, in a fixed order, so a
stream is a pure function of the ground truth, the parameters and the seed. Errors use
the decoupled SE(3) parameterisation (a rotation vector about a centre, then a
translation), accurate for the small errors involved.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping, Optional

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.special import ndtri

from livepose.core.errors import ConfigError
from livepose.core.posestream.ops import lost_pose, sort_stream
from livepose.core.posestream.stream import PoseStream

#: written into every simulated stream's meta, so figures can say which model made them
MODEL_VERSION = 2


@dataclass(frozen=True)
class SimulatorParams:
    """Knobs of the simulator; the presets below fix them. Sources and figures: docs/data.md.

    Lengths in metres, angles in degrees, times in seconds of video, rates per minute.
    """

    # front-end: odometry drift, a random walk on the relative motion (path = metres
    # travelled + rot_weight_m_per_rad per radian turned)
    drift_bias_m_per_m: float = 0.01  # systematic: 1 % of the path
    drift_walk_m_per_sqrt_m: float = 0.012  # random: RMS 1.2 cm after 1 m, 3.8 cm after 10 m
    drift_rot_bias_deg_per_m: float = 0.1
    drift_rot_walk_deg_per_sqrt_m: float = 0.2
    rot_weight_m_per_rad: float = 0.3
    quality_sigma: float = 0.3  # tracking quality varies: a log-normal drift and noise multiplier ...
    quality_time_s: float = 2.0  # ... that changes over about this long
    # front-end: tracking noise, independent per frame (RMS of the translation, of the angle)
    jitter_trans_m: float = 0.0025
    jitter_rot_deg: float = 0.08
    # back-end: update ticks and local refinement
    refine_hz: float = 3.0
    refine_window_s: float = 1.0
    refine_gain: float = 0.5
    # back-end: loop closure
    loop_radius_m: float = 0.6
    loop_angle_deg: float = 40.0
    loop_min_path_m: float = 3.0
    loop_cooldown_s: float = 2.0
    loop_residual_m: float = 0.02
    loop_residual_rot_deg: float = 0.2
    # episodes: lost tracking and relocalisation
    lost_per_min: float = 4.0  # stretches per minute of video (at least one when > 0)
    lost_min_s: float = 0.2
    lost_max_s: float = 0.5
    reloc_jump_m: float = 3.0  # median relocalisation error ...
    reloc_jump_spread: float = 0.15  # ... and the sigma of its log-normal
    reloc_jump_rot_deg: float = 5.0
    reloc_fix_s: float = 0.3  # until the relocalised track is re-registered against the map
    # episodes: slips (fast motion, blur, repetitive structure: the tracker locks onto a
    # wrong alignment), held until the back-end re-registers the track
    slip_per_min: float = 10.0
    slip_m: float = 1.0  # median size ...
    slip_spread: float = 0.3  # ... and the sigma of its log-normal
    slip_rot_deg: float = 2.0
    slip_ramp_s: float = 0.0  # 0: one frame, the tracker jumps to the wrong alignment
    slip_hold_s: float = 1.1

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ConfigError(f"posestream.params.{f.name}: expected a finite number >= 0, got {value!r}")
        if self.refine_hz <= 0:
            raise ConfigError(f"posestream.params.refine_hz: expected a rate > 0 (update ticks per second), got {self.refine_hz!r}")
        if self.lost_min_s > self.lost_max_s:
            raise ConfigError(f"posestream.params.lost_min_s ({self.lost_min_s}) must not exceed lost_max_s ({self.lost_max_s})")
        if self.refine_gain > 1:
            raise ConfigError(f"posestream.params.refine_gain: expected a fraction in [0, 1], got {self.refine_gain!r}")
        if self.loop_angle_deg > 180:
            raise ConfigError(f"posestream.params.loop_angle_deg: expected an angle in [0, 180], got {self.loop_angle_deg!r}")


PRESETS: dict[str, SimulatorParams] = {
    # the statistics of the paper's BundleFusion streams on ScanNet; calibrated on the
    # synthetic rooms and the hololens sample (docs/data.md)
    "scannet_like": SimulatorParams(),
    # a good tracker: a few centimetres of drift, no lost tracking, rare small slips
    "mild": SimulatorParams(
        drift_bias_m_per_m=0.005, drift_walk_m_per_sqrt_m=0.008, drift_rot_bias_deg_per_m=0.1, drift_rot_walk_deg_per_sqrt_m=0.1,
        jitter_trans_m=0.0015, jitter_rot_deg=0.05, lost_per_min=0.0, slip_per_min=3.0, slip_m=0.25, slip_rot_deg=0.5,
    ),
    # a struggling tracker: more drift and noise, frequent slips and relocalisations, larger errors
    "severe": SimulatorParams(
        drift_bias_m_per_m=0.02, drift_walk_m_per_sqrt_m=0.02, drift_rot_bias_deg_per_m=0.4, drift_rot_walk_deg_per_sqrt_m=0.5,
        jitter_trans_m=0.004, jitter_rot_deg=0.15, lost_per_min=6.0, lost_max_s=1.0, reloc_jump_m=3.5, reloc_jump_rot_deg=10.0,
        slip_per_min=8.0, slip_m=1.6, slip_rot_deg=4.0, slip_hold_s=2.2,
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
    if not isinstance(overrides, Mapping):
        raise ConfigError(f"posestream.params: expected a mapping of simulator parameters, got {overrides!r}")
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

    The set-up phases (path geometry, drift directions, episodes, tracking quality) run
    in the constructor; :meth:`run` then walks the frames: the front-end tracks each new
    frame (drift, noise, episodes); at every back-end tick (and at the last frame) the
    corrections (relocalise, re-register, close loops, refine locally) are issued as one
    event. Every random draw comes from one generator in a fixed order.
    """

    def __init__(self, gt_poses: np.ndarray, params: SimulatorParams | str = "scannet_like", seed: int = 0, fps: float = 30.0) -> None:
        self.p = params_from_config({"preset": params}) if isinstance(params, str) else params
        self.G = np.asarray(gt_poses, dtype=np.float64).reshape(-1, 4, 4)
        self.N = int(self.G.shape[0])
        self.seed = int(seed)
        self.fps = float(fps)
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise ConfigError(f"posestream.fps: expected a frame rate > 0, got {fps!r}")
        self.rng = np.random.default_rng([self.seed, 1729, MODEL_VERSION])
        p = self.p
        self.tick_every = max(1, int(round(self.fps / p.refine_hz)))
        self.window = max(1, int(round(p.refine_window_s * self.fps)))
        self.cooldown = int(round(p.loop_cooldown_s * self.fps))
        self.cos_loop = math.cos(math.radians(p.loop_angle_deg))
        self._path_geometry()
        self._draw_drift_directions()
        self._plan_episodes()
        self._draw_tracking_quality()
        N = self.N
        self.drift = np.eye(4)  # the front-end's current world-frame error
        self.err = np.full((N, 4, 4), np.nan)  # current world-frame error of every frame's estimate
        self.jitter = np.zeros((N, 6))  # camera-frame tracking noise (rotvec, trans) of every frame's estimate
        self.offsets = np.tile(np.eye(4), (N, 1, 1))  # the episode error inside err, removed at re-registration
        self.out = _Emitter()
        self.last_loop = -(10**9)
        self.anchor = 0  # frames up to here are tied to the map by a loop closure (or are the start)
        self.loops: list[tuple[int, int]] = []

    # ------------------------------------------------------------------ set-up phases

    def _path_geometry(self) -> None:
        """Path of every frame step (metres + rot_weight_m_per_rad per radian) and "up"."""
        G, N, p = self.G, self.N, self.p
        self.has_gt = np.isfinite(G).all(axis=(1, 2))
        self.centres = np.where(self.has_gt[:, None], G[:, :3, 3], np.nan)
        self.axes = np.where(self.has_gt[:, None], G[:, :3, 2], np.nan)
        step = np.zeros(N)
        if N > 1:
            both = self.has_gt[1:] & self.has_gt[:-1]
            rel = np.einsum("nji,njk->nik", G[:-1, :3, :3], G[1:, :3, :3])
            ang = np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1))
            move = np.linalg.norm(G[1:, :3, 3] - G[:-1, :3, 3], axis=1) + p.rot_weight_m_per_rad * ang
            step[1:] = np.where(both, move, 0.0)
        self.step = step
        self.path_total = float(step.sum())
        self.path_len = np.cumsum(step)
        # gravity keeps roll and pitch honest: rotation drift and jumps are mostly about "up"
        # (estimated as minus the mean camera y axis, OpenCV y points down)
        down = np.nanmean(G[self.has_gt, :3, 1], axis=0) if self.has_gt.any() else np.array([0.0, 1.0, 0.0])
        self.up = -down / max(float(np.linalg.norm(down)), 1e-9)

    def _shaped(self, vertical: float) -> np.ndarray:
        """A random 3-vector with E|v|^2 = 1 whose component along "up" is ``vertical`` times the others."""
        v = self.rng.normal(size=3)
        v = v + (vertical - 1.0) * (v @ self.up) * self.up
        return v / math.sqrt(2.0 + vertical * vertical)

    def _draw_drift_directions(self) -> None:
        """A fixed bias direction per sequence: mostly horizontal translation, mostly yaw."""
        bias_t = self._shaped(0.3)
        self.bias_t = bias_t / np.linalg.norm(bias_t)
        bias_r = self._shaped(3.0)
        self.bias_r = bias_r / np.linalg.norm(bias_r)

    def _next_tick(self, t: int) -> int:
        """The first back-end tick at or after frame t (ticks: t % tick_every == tick_every - 1)."""
        k = self.tick_every
        return t + (k - 1 - t) % k

    def _plan_episodes(self) -> None:
        """Lost stretches and slips, one per equal slice of the sequence away from its ends.

        Their count follows the duration, in random order, so short sequences get their
        share and the statistics do not hinge on a lucky draw. An episode starts at
        ``start``; its error is complete at ``end`` (a lost stretch: tracking resumes
        there, frames start..end-1 are lost); the back-end re-estimates lost frames at
        the first tick from ``end`` (``reloc``) and removes the error at the tick ``fix``.
        """
        p, N, fps, rng = self.p, self.N, self.fps, self.rng
        minutes = N / fps / 60.0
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
                hold = max(1, int(round(p.reloc_fix_s * fps)))
            else:
                ramp = max(1, int(round(p.slip_ramp_s * fps * rng.uniform(0.7, 1.3))))
                hold = max(1, int(round(p.slip_hold_s * fps * rng.uniform(0.7, 1.3))))
            span = ramp + hold + 2 * self.tick_every  # room for the ticks the back-end waits for
            if hi - lo <= span + 1:
                continue
            start = int(rng.integers(lo, hi - span))
            end = start + ramp
            reloc = self._next_tick(end)
            fix = self._next_tick(max(end + hold, reloc + 1))
            if fix >= min(hi, N - 1):
                continue
            ep = {"kind": kind, "start": start, "end": end, "reloc": reloc, "fix": fix}
            if kind == "lost":
                self.lost[start:end] = True
            self.episodes.append(ep)
        # sizes stratified like the times: the k-th of K episodes of a kind draws its
        # log-normal quantile from its own K-th of the distribution (in random order), so
        # a short sequence gets small and large ones instead of a lucky or unlucky pair;
        # the tails beyond 2 sigma are left out (a slip stays under ~1.8 x slip_m)
        for kind in ("lost", "slip"):
            mine = [ep for ep in self.episodes if ep["kind"] == kind]
            if mine:
                quantiles = (rng.permutation(len(mine)) + rng.uniform(size=len(mine))) / len(mine)
                for ep, q in zip(mine, quantiles):
                    ep["size_z"] = float(ndtri(0.025 + 0.95 * q))  # the central 95 %: within 2 sigma
        self.episode_at = np.full(N, -1)
        for k, ep in enumerate(self.episodes):
            self.episode_at[ep["start"]:ep["fix"]] = k

    def _draw_tracking_quality(self) -> None:
        """Texture, motion blur: a smooth log-normal multiplier of the drift rate and the noise."""
        p, N, rng = self.p, self.N, self.rng
        self.quality = np.ones(N)
        if p.quality_sigma > 0 and N:
            a = math.exp(-1.0 / max(p.quality_time_s * self.fps, 1e-9))
            z = rng.normal(size=N)
            for f in range(1, N):
                z[f] = a * z[f - 1] + math.sqrt(1 - a * a) * z[f]
            self.quality = np.exp(p.quality_sigma * z - 0.5 * p.quality_sigma**2)

    # ------------------------------------------------------------------ front-end

    def _estimate(self, f: int) -> np.ndarray:
        return self.err[f] @ self.G[f] @ _err(self.jitter[f, :3], self.jitter[f, 3:])

    def _track(self, t: int) -> None:
        """Odometry drift: frame t's step adds bias + walk in proportion to its path."""
        if not (self.has_gt[t] and t > 0) or self.step[t] <= 0:
            return
        p = self.p
        s = self.step[t] * self.quality[t]
        dtrans = p.drift_bias_m_per_m * s * self.bias_t + p.drift_walk_m_per_sqrt_m * math.sqrt(s) * self._shaped(0.3)
        drot = math.radians(p.drift_rot_bias_deg_per_m) * s * self.bias_r + math.radians(p.drift_rot_walk_deg_per_sqrt_m) * math.sqrt(s) * self._shaped(3.0)
        centre = self.drift[:3, :3] @ self.centres[t] + self.drift[:3, 3]  # where the track puts the camera
        self.drift = _about(centre, drot, dtrans) @ self.drift

    def _nearest_centre(self, t: int) -> np.ndarray:
        """The camera centre at t, or at the nearest frame with ground truth (origin if none)."""
        known = np.flatnonzero(self.has_gt)
        if known.size == 0:
            return np.zeros(3)
        return self.centres[known[np.argmin(np.abs(known - t))]].copy()

    def _episode_offset(self, t: int) -> np.ndarray:
        """The episode error at t (identity outside episodes); its size is drawn when it starts."""
        p = self.p
        k_ep = int(self.episode_at[t])
        if k_ep < 0:
            return np.eye(4)
        ep = self.episodes[k_ep]
        if t == ep["start"]:
            direction = self._shaped(0.3)
            direction /= np.linalg.norm(direction)
            if ep["kind"] == "lost":
                size, rot = p.reloc_jump_m * math.exp(p.reloc_jump_spread * ep["size_z"]), p.reloc_jump_rot_deg
            else:
                size, rot = p.slip_m * math.exp(p.slip_spread * ep["size_z"]), p.slip_rot_deg
            ep["rotvec"] = math.radians(rot) * self._shaped(3.0)
            ep["trans"] = size * direction
            ep["centre"] = self._nearest_centre(t)
        # lost: the jump is there when tracking resumes; slip: the error grows over the ramp
        ramp = 1.0 if ep["kind"] == "lost" else min(1.0, (t - ep["start"] + 1) / (ep["end"] - ep["start"]))
        return _about(ep["centre"], ramp * ep["rotvec"], ramp * ep["trans"])

    def _estimate_new_frame(self, t: int, offset: np.ndarray) -> None:
        """Frame t's tracking estimate: drift, the episode's error and the tracking noise."""
        p = self.p
        self.offsets[t] = offset
        if self.has_gt[t] and not self.lost[t]:
            self.err[t] = offset @ self.drift
            scale = self.quality[t]
            self.jitter[t, :3] = math.radians(p.jitter_rot_deg) * scale * self.rng.normal(size=3) / math.sqrt(3)
            self.jitter[t, 3:] = p.jitter_trans_m * scale * self.rng.normal(size=3) / math.sqrt(3)

    # ------------------------------------------------------------------ back-end (at ticks)

    def _relocalise(self, t: int, touched: set[int]) -> None:
        """Lost frames of a stretch tracking resumed after are re-estimated, with its error."""
        for ep in self.episodes:
            if ep["kind"] == "lost" and ep["reloc"] == t:
                for f in range(ep["start"], ep["end"]):
                    if self.has_gt[f]:
                        self.lost[f] = False
                        self.offsets[f] = self.offsets[ep["end"]]
                        self.err[f] = self.offsets[f] @ self.drift
                        self.jitter[f] = 0.0
                        touched.add(f)

    def _reregister(self, t: int, touched: set[int]) -> None:
        """The track is re-registered against the map: the episode's error is removed."""
        for ep in self.episodes:
            if ep["fix"] == t:
                for f in range(ep["start"], t):
                    if self.has_gt[f] and not self.lost[f]:
                        self.err[f] = np.linalg.inv(self.offsets[f]) @ self.err[f]
                        self.offsets[f] = np.eye(4)
                        touched.add(f)

    def _close_loop(self, t: int, touched: set[int]) -> None:
        """Back at a mapped place: the error is made consistent with it, spread since the last closure."""
        p, err = self.p, self.err
        k_ep = int(self.episode_at[t])
        mis_registered = k_ep >= 0 and t < self.episodes[k_ep]["fix"]  # no loop while the track is off the map
        if not self.has_gt[t] or self.lost[t] or mis_registered or t - self.last_loop < self.cooldown:
            return
        far = self.path_len[t] - self.path_len[:t] >= p.loop_min_path_m
        cand = np.flatnonzero(far)
        if cand.size == 0:
            return
        ok = (
            ~self.lost[cand]
            & self.has_gt[cand]
            & (self.episode_at[cand] < 0)
            & (np.linalg.norm(self.centres[cand] - self.centres[t], axis=1) < p.loop_radius_m)
            & (self.axes[cand] @ self.axes[t] > self.cos_loop)
        )
        if not ok.any():
            return
        i = int(cand[np.flatnonzero(ok)[-1]])  # the most recent match: the best-registered view of the place
        residual = _err(math.radians(p.loop_residual_rot_deg) * self.rng.normal(size=3) / math.sqrt(3),
                        p.loop_residual_m * self.rng.normal(size=3) / math.sqrt(3))
        correction = residual @ err[i] @ np.linalg.inv(err[t])
        start = max(i, self.anchor)
        span = max(self.path_len[t] - self.path_len[start], 1e-9)
        centre_t = err[t][:3, :3] @ self.centres[t] + err[t][:3, 3]
        for f in range(start + 1, t + 1):
            if self.has_gt[f] and not self.lost[f]:
                w = (self.path_len[f] - self.path_len[start]) / span
                err[f] = _scaled(correction, w, centre_t) @ err[f]
                touched.add(f)
        self.drift = err[t].copy()  # tracking continues from the corrected pose
        self.last_loop = t
        self.anchor = t
        self.loops.append((i, t))

    def _refine_locally(self, t: int, touched: set[int]) -> None:
        """Intra-chunk bundle adjustment: the recent frames lose part of their tracking noise."""
        p = self.p
        for f in range(max(0, t - self.window + 1), t):
            if self.has_gt[f] and not self.lost[f]:
                self.jitter[f] *= 1.0 - p.refine_gain
                touched.add(f)

    def _back_end(self, t: int) -> None:
        """One tick: every correction, then each corrected earlier frame issued once."""
        touched: set[int] = set()
        self._relocalise(t, touched)
        self._reregister(t, touched)
        self._close_loop(t, touched)
        self._refine_locally(t, touched)
        for f in sorted(touched - {t}):
            self.out.emit(t, f, self._estimate(f))

    # ------------------------------------------------------------------ the run

    def run(self) -> PoseStream:
        """Walk the frames; frame t's own estimate is the last one issued at t."""
        for t in range(self.N):
            self._track(t)
            self._estimate_new_frame(t, self._episode_offset(t))
            if t % self.tick_every == self.tick_every - 1 or t == self.N - 1:
                self._back_end(t)
            self.out.emit(t, t, self._estimate(t) if self.has_gt[t] and not self.lost[t] else lost_pose())
        meta = {
            "name": "simulated",
            "model": MODEL_VERSION,
            "seed": self.seed,
            "path_m": self.path_total,
            "tick_every": self.tick_every,
            "loop_closures": self.loops,
            "lost_stretches": [(e["start"], e["end"]) for e in self.episodes if e["kind"] == "lost"],
            "slips": [(e["start"], e["end"], e["fix"]) for e in self.episodes if e["kind"] == "slip"],
        }
        out = self.out
        return sort_stream(np.array(out.issued, dtype=np.int64), np.array(out.frame, dtype=np.int64), np.array(out.poses).reshape(-1, 4, 4), meta)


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
