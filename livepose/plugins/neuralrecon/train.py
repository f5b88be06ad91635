"""``livepose train method=neuralrecon``: G+ and G- trained with a time-dependent ground truth.

Data. Each training scene is replayed through the core scheduler (:class:`OnlineSession`,
strategy ``deintegrate``) with a pose stream (``method.train.posestream``, by default the
``simulated`` / ``scannet_like`` stream), and the sequence of calls the scheduler makes
(integrate bundle, de-integrate stale bundle, re-integrate with new poses), each with the
time step t at which it made it, is recorded once: the *trace*. Frames are decoded at the
network size by the shared :class:`~livepose.core.training.data.SceneCache`.

Episodes (one optimiser step each; every choice comes from the harness's ``rng``):

- *update episode*: integrate a neighbouring bundle, integrate the target bundle with the
  poses it was integrated with, de-integrate it with those stale poses (G-), re-integrate
  it with its corrected poses (G+);
- *integration episode*: two or three consecutive integrations (G+ only).

Each episode starts from an empty scene. After every step the loss (occupancy BCE +
log-TSDF L1, per level, as NeuralRecon) is taken against the ground truth of that moment
(``method.train.target``), fused with NeuralRecon's rule (:func:`geometry.fuse_tsdf_at`, one
truncation of 3 voxels per level) at the query voxels:

- ``integrated`` (default): the GT depths of the keyframes of the bundles the episode holds
  integrated *now*, each at the pose it is integrated with now. Not the paper's Eq. 1: it
  leaves out the frames that are no keyframe and the bundles not (or no longer) integrated,
  and keeps a bundle's integrated poses after the stream moved them.
- ``live``: the paper's Eq. 1 (:func:`live_views`): the GT depth of every frame of the stream
  up to the call's time t, each at the pose the stream holds for it at t
  (``PoseStream.poses_at``); frames lost at t are left out. ``method.train.live_stride`` s > 1
  keeps frames 0, s, 2s, ... and t only (a departure, for the cost of decoding every frame).

The hidden state passed between steps is detached (truncated back-propagation, one step deep).
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Optional

import numpy as np
import torch

from livepose.core.errors import ConfigError, DataFormatError
from livepose.core.interfaces import Deintegrator, Frame, Integrator, MethodParts, Reconstruction, pose_is_valid
from livepose.core.training import TrainContext, TrainRecipe, batchnorm_recalibration, load_final_weights
from livepose.core.training.data import scene_configs
from livepose.plugins.neuralrecon.config import TRAIN_TARGETS, NeuralReconMethodConfig
from livepose.plugins.neuralrecon.geometry import fuse_tsdf_at
from livepose.plugins.neuralrecon.model import NeuralRecon, NeuralReconConfig

__all__ = ["Call", "record_trace", "make_episodes", "make_chain_episodes", "run_episode", "live_views",
           "NeuralReconRecipe", "network_config", "export_weights"]


@dataclass
class Call:
    """One scheduler call: ``op`` ('integrate' | 'deintegrate'), frame indices, (N, 4, 4) poses.

    ``t``: the time step (newest frame index) at which the scheduler made it; the live target
    fuses the frames up to ``t`` at the stream's poses at ``t`` (-1: unknown, refused there).
    """

    op: str
    frames: tuple
    poses: np.ndarray
    t: int = -1


class _NullScene(Reconstruction):
    def extract_mesh(self):  # pragma: no cover - never asked during recording
        import trimesh

        return trimesh.Trimesh()

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state) -> None:
        pass


class _Recorder(Integrator, Deintegrator):
    def __init__(self, log: list, op: str) -> None:
        self.log, self.op = log, op

    def integrate(self, reconstruction, bundle) -> None:
        self.log.append(Call("integrate", tuple(bundle.frame_indices), bundle.poses.copy()))

    def deintegrate(self, reconstruction, bundle) -> None:
        self.log.append(Call("deintegrate", tuple(bundle.frame_indices), bundle.poses.copy()))


def record_trace(stream: Any, n_frames: int, filter_cfg: Any = None) -> list[Call]:
    """Replay a :class:`PoseStream` through the scheduler (strategy ``deintegrate``); return its calls."""
    from livepose.core.scheduler.session import OnlineSession

    log: list[Call] = []
    parts = MethodParts(new_reconstruction=_NullScene, integrator=_Recorder(log, "integrate"),
                        deintegrator=_Recorder(log, "deintegrate"))
    session = OnlineSession(parts, "deintegrate", filter_cfg)
    events = {t: poses for t, poses in stream.events()}
    dummy = np.zeros((1, 1, 3), dtype=np.uint8)
    for t in range(n_frames):
        issued = events.get(t, {})
        own = issued.get(t)
        session.add_frame(Frame(t, dummy, np.eye(3)), own if own is not None else np.full((4, 4), np.nan))
        others = {f: p for f, p in issued.items() if f != t}
        if others:
            session.update_poses(others)
        before = len(log)
        session.step()
        for call in log[before:]:
            call.t = t
    return log


def _updates(trace: list[Call]):
    """(j, call): every de-integration at trace[j] whose re-integration follows it."""
    for j, call in enumerate(trace):
        if call.op == "deintegrate" and j + 1 < len(trace) and trace[j + 1].op == "integrate":
            yield j, call


def make_episodes(trace: list[Call]) -> list[list[Call]]:
    """Every update episode the trace offers (see the module docstring)."""
    episodes = []
    for j, call in _updates(trace):
        # the target's integration with the poses it is de-integrated with: the trace's last one (its time t)
        own = next((c for c in reversed(trace[:j]) if c.op == "integrate" and c.frames == call.frames
                    and np.array_equal(c.poses, call.poses)), None)
        target = Call("integrate", call.frames, call.poses, own.t if own is not None else call.t)
        ctx = next((c for c in reversed(trace[:j]) if c.op == "integrate" and set(c.frames) != set(call.frames)), None)
        episodes.append(([ctx] if ctx is not None else []) + [target, call, trace[j + 1]])
    return episodes


def make_chain_episodes(trace: list[Call], chain_calls: int) -> list[list[Call]]:
    """Update episodes that replay the trace before the update, so G- meets a worked state.

    For every de-integration followed by its re-integration: the (up to) ``chain_calls``
    trace calls before it, extended back to the target bundle's own integration, then the
    two update calls. A de-integration in that window of a bundle integrated before the
    window is dropped (the episode starts from an empty scene); its re-integration then
    integrates the bundle afresh. Only the last two calls are supervised.
    """
    episodes = []
    for j, call in _updates(trace):
        key = frozenset(call.frames)
        last = next((i for i in range(j - 1, -1, -1)
                     if trace[i].op == "integrate" and frozenset(trace[i].frames) == key), None)
        if last is None:
            continue
        held: set = set()
        calls: list[Call] = []
        for c in trace[min(max(0, j - int(chain_calls)), last): j]:
            k = frozenset(c.frames)
            if c.op == "integrate":
                held.add(k)
                calls.append(c)
            elif k in held:
                held.discard(k)
                calls.append(c)
        episodes.append(calls + [call, trace[j + 1]])
    return episodes


class _Scene:
    """A training scene: frames at the network size, its trace and its episodes.

    ``chain_calls`` 0: the short update episodes of :func:`make_episodes` (supervised: the
    target's integration, de-integration, re-integration); > 0: those of
    :func:`make_chain_episodes` (supervised: the last two calls). ``stream``: the pose stream
    the trace was recorded with (the live target reads its poses at t; None: no live target).
    """

    #: live views kept per scene (the calls of one episode share few times t)
    live_cache_size = 8

    def __init__(self, cache: Any, trace: list[Call], chain_calls: int = 0, stream: Any = None,
                 n_frames: Optional[int] = None, live_stride: int = 1) -> None:
        self.cache = cache
        self.trace = trace
        self.stream = stream
        self.n_frames = n_frames
        self.live_stride = int(live_stride)
        self.integrations = [i for i, c in enumerate(trace) if c.op == "integrate"]
        self.updates = make_chain_episodes(trace, chain_calls) if chain_calls > 0 else make_episodes(trace)
        self.n_supervised = 2 if chain_calls > 0 else 3
        self._live: OrderedDict[int, tuple[list[int], np.ndarray]] = OrderedDict()


def live_views(scene: _Scene, t: int) -> tuple[list[int], np.ndarray]:
    """The paper's live GT views at time t (Eq. 1): every frame 0..t with a valid pose at t, and those (F, 4, 4) poses.

    The poses are the stream's current estimates at t (``PoseStream.poses_at``), not the ones
    the frames' bundles were integrated with; a frame lost at t, or without a usable GT frame
    in the scene cache (``SceneCache.valid_indices``), is left out. ``scene.live_stride`` > 1
    keeps frames 0, s, 2s, ... and t only (the evaluation's ``selected_frames``, a departure:
    docs/neuralrecon.md). Kept per (scene, t).
    """
    from livepose.core.evaluation.live_gt import selected_frames

    if scene.stream is None:
        raise ConfigError("method.train.target=live: this training scene has no pose stream to read the poses at t from")
    if t < 0:
        raise ValueError("method.train.target=live: a call without its trace time t (Call.t)")
    hit = scene._live.get(t)
    if hit is not None:
        scene._live.move_to_end(t)
        return hit
    n = t + 1 if scene.n_frames is None else min(t + 1, int(scene.n_frames))
    poses = scene.stream.poses_at(t, n)
    usable = getattr(scene.cache, "valid_indices", None)
    usable = set(usable) if usable is not None else None
    frames = [int(i) for i in selected_frames(n - 1, scene.live_stride)
              if pose_is_valid(poses[i]) and (usable is None or i in usable)]
    out = (frames, poses[frames] if frames else np.zeros((0, 4, 4)))
    scene._live[t] = out
    if len(scene._live) > scene.live_cache_size:
        scene._live.popitem(last=False)
    return out


def run_episode(model: NeuralRecon, scene: _Scene, calls: list[Call], max_depth: float,
                n_context: int = 0, exact_site_removal: bool = False,
                target: str = "integrated") -> tuple[torch.Tensor, dict]:
    """Run the calls from an empty scene; return the mean step loss and per-kind figures.

    The first ``n_context`` calls only build the scene (no loss), the others are supervised,
    each against ``target`` (module docstring): ``integrated`` (the keyframes of the bundles
    integrated now, at their integrated poses) or ``live`` (:func:`live_views` at the call's t).
    ``exact_site_removal``: key every call by its frames, as the method does at inference
    with ``method.exact_site_removal=true``, so a de-integration deletes the sites no
    remaining bundle produced before G+ sees the state.
    """
    if target not in TRAIN_TARGETS:
        raise ConfigError(f"method.train.target: expected {' | '.join(TRAIN_TARGETS)}, got {target!r}")
    state = model.new_state()
    integrated: dict[int, np.ndarray] = {}
    losses, figures = [], {"new": [], "deint": [], "reint": []}
    seen: set = set()
    for n, call in enumerate(calls):
        frames = [scene.cache.frame(i) for i in call.frames]
        if call.op == "integrate":
            kind = "reint" if frozenset(call.frames) in seen else "new"
            for i, p in zip(call.frames, call.poses):
                integrated[i] = p
            seen.add(frozenset(call.frames))
        else:
            kind = "deint"
            for i in call.frames:
                integrated.pop(i, None)
        if target == "live":
            live_frames, gt_poses = live_views(scene, call.t) if n >= n_context else ([], np.zeros((0, 4, 4)))
            gt_frames = [scene.cache.frame(i) for i in live_frames]
        else:
            gt_frames = [scene.cache.frame(i) for i in integrated]
            gt_poses = np.stack([integrated[i] for i in integrated]) if integrated else np.zeros((0, 4, 4))

        def gt(level: int, points: np.ndarray, _f=gt_frames, _p=gt_poses) -> np.ndarray:
            trunc = 3.0 * model.cfg.voxel_size * 2 ** (2 - level)
            return fuse_tsdf_at(points, [f.depth for f in _f], [f.intrinsics for f in _f], _p, trunc, max_depth)

        images = torch.from_numpy(np.stack([f.image for f in frames]))
        ks = np.stack([f.intrinsics for f in frames])
        key = frozenset(call.frames) if exact_site_removal else None
        if n < n_context:  # builds the scene the supervised steps start from; no loss, no graph
            with torch.no_grad():
                model.process_fragment(state, images, ks, call.poses, mode=call.op, key=key)
            continue
        res = model.process_fragment(state, images, ks, call.poses, mode=call.op, gt=gt, key=key)
        if res.loss is not None:
            losses.append(res.loss)
            figures[kind].append(float(res.loss.detach()))
    loss = torch.stack(losses).mean() if losses else torch.zeros((), device=model.device, requires_grad=True)
    return loss, {f"loss_{k}": float(np.mean(v)) for k, v in figures.items() if v}


def _open(cfg_node: Mapping[str, Any], size: tuple[int, int], posestream: Mapping[str, Any], filter_cfg: Any,
          max_frames: Optional[int], chain_calls: int = 0, live_stride: int = 1) -> _Scene:
    from livepose.core.datasets import open_dataset
    from livepose.core.plugins import get_posestream
    from livepose.core.training.data import SceneCache

    dataset = open_dataset(dict(cfg_node))
    stream = get_posestream(str(posestream.get("name", "simulated"))).make(dict(posestream), dataset)
    n = len(dataset) if not max_frames else min(len(dataset), int(max_frames))
    trace = record_trace(stream, n, filter_cfg)
    if not trace:
        raise ConfigError(f"training scene {dict(cfg_node)}: the scheduler issued no bundle in {n} frames")
    return _Scene(SceneCache(dataset, size), trace, chain_calls, stream=stream, n_frames=n, live_stride=live_stride)


def validate_episodes(model: NeuralRecon, val_scenes: list[_Scene], exact_site_removal: bool = False,
                      target: str = "integrated") -> dict:
    """Mean step loss per kind (new / deint / reint) on fixed held-out episodes (2 per scene).

    ``val_loss_*`` against ``target``; with ``target=live`` also ``val_integrated_loss_*``
    against the integrated target, so runs trained with either target compare on one figure.
    """
    rng = np.random.default_rng(0)
    figs: dict[str, list] = {}
    prefixes = {target: "val_"} if target == "integrated" else {target: "val_", "integrated": "val_integrated_"}
    for scene in val_scenes:
        picks = [scene.updates[int(i)] for i in rng.permutation(len(scene.updates))[:2]]
        if not picks:
            picks = [[scene.trace[i] for i in scene.integrations[:2]]]
        for calls in picks:
            for kind, prefix in prefixes.items():
                _, f = run_episode(model, scene, calls, model.cfg.max_depth, exact_site_removal=exact_site_removal,
                                   target=kind)
                for key, v in f.items():
                    figs.setdefault(prefix + key, []).append(v)
    return {k: float(np.mean(v)) for k, v in figs.items()}


def network_config(cfg: NeuralReconMethodConfig) -> NeuralReconConfig:
    """The network trained: ``method.train.model`` with the set fields of ``method.model`` on top."""
    return NeuralReconConfig.from_mapping({**cfg.train.model.given(), **cfg.model.given()})


class NeuralReconRecipe(TrainRecipe):
    """``livepose train method=neuralrecon``: update and integration episodes (module docstring).

    The core runs it (:func:`livepose.core.training.run_recipe`): run folder, seed (before
    :meth:`setup`, so the network's initial weights follow it), threads, resume, the
    BatchNorm re-estimation after the last step (:meth:`recalibrate`), validation (once,
    after that re-estimation) and the float16 export.
    """

    export_dtype = "float16"  # the shipped files: half the size; loading casts back
    #: the core moves the network to ``device``; an episode's images, cameras, scene state and
    #: live GT reach it inside :meth:`NeuralRecon.process_fragment` (the GT fusion is numpy, on the CPU)
    devices = ("cpu", "cuda")
    #: MNASNet's BatchNorm momentum is torchvision's 0.0003: after a few hundred CPU steps
    #: its running statistics are still near their initial values and eval mode predicted
    #: no occupancy at all (every logit < 0) until they were re-estimated on 24 fragments
    bn_recalibration_batches = 24
    ignored_data_keys = {"stride": "each training scene is replayed frame by frame through the online scheduler, "
                                   "which picks the keyframes; data.max_frames shortens a scene"}

    def setup(self, ctx: TrainContext) -> NeuralRecon:
        from livepose.core.config import get

        amp = get(ctx.cfg, "optim.amp", "off")
        if amp not in ("off", False):  # False: YAML's unquoted off (the core reads it as off too); refused before any scene is prepared, not as a dtype error at the first step
            raise ConfigError(f"optim.amp={amp}: method neuralrecon trains in float32 only (so does the original); "
                              "livepose/core/nn/sparse.py's KernelMap.conv adds autocast's lower-precision "
                              "products into float32 sums (index_add) and fails; use optim.amp=off")
        cfg: NeuralReconMethodConfig = ctx.method
        tcfg = cfg.train
        self.model_cfg = network_config(cfg)
        self.exact = cfg.exact_site_removal
        self.target = tcfg.target
        self.update_fraction = tcfg.update_fraction
        self.posestream = dict(tcfg.posestream)
        size = (self.model_cfg.image_height, self.model_cfg.image_width)
        # read first: a missing or malformed file is named before any scene is prepared
        init = load_final_weights(tcfg.init) if tcfg.init else None
        t0 = time.monotonic()
        self.live_stride = tcfg.live_stride
        self.scenes = [_open(c, size, self.posestream, tcfg.filter, ctx.data.get("max_frames"), tcfg.chain_calls,
                             tcfg.live_stride) for c in scene_configs(ctx.data.get("train_scenes"))]
        self.val_scenes = [_open(c, size, self.posestream, tcfg.filter, ctx.data.get("val_max_frames"),
                                 live_stride=tcfg.live_stride) for c in scene_configs(ctx.data.get("val_scenes"))]
        if not self.scenes:
            raise ConfigError("train.data.train_scenes: neuralrecon needs at least one training scene")
        self.prep_seconds = time.monotonic() - t0
        model = NeuralRecon(self.model_cfg)
        if init is not None:
            try:
                model.load_state_dict(init["state_dict"])
            except RuntimeError as exc:
                raise DataFormatError(f"{tcfg.init} (method.train.init): weights do not fit the network of "
                                      f"method.train.model: {exc}") from exc
        return model

    def counts(self) -> dict[str, int]:
        return {"train_scenes": len(self.scenes), "update_episodes": sum(len(s.updates) for s in self.scenes),
                "integrations": sum(len(s.integrations) for s in self.scenes)}

    def batches(self, split: str, rng: np.random.Generator):
        """(scene index, calls, unsupervised context calls): an update episode with probability update_fraction."""
        while True:
            s = int(rng.integers(len(self.scenes)))
            scene = self.scenes[s]
            if scene.updates and rng.random() < self.update_fraction:
                calls = scene.updates[int(rng.integers(len(scene.updates)))]
                yield s, calls, len(calls) - scene.n_supervised  # the context builds the scene, unsupervised
            else:
                k = int(rng.integers(len(scene.integrations)))
                first = max(0, k - int(rng.integers(1, 3)))
                yield s, [scene.trace[i] for i in scene.integrations[first: k + 1]], 0

    def loss(self, model: NeuralRecon, batch: tuple) -> tuple[torch.Tensor, dict]:
        s, calls, n_context = batch
        return run_episode(model, self.scenes[s], calls, self.model_cfg.max_depth, n_context, self.exact,
                           self.target)

    def validate(self, model: NeuralRecon) -> Optional[dict]:
        return validate_episodes(model, self.val_scenes, self.exact, self.target) if self.val_scenes else None

    def meta(self) -> dict[str, Any]:
        return {"model": self.model_cfg.to_dict(), "posestream": self.posestream, "data": self.counts(),
                "exact_site_removal": self.exact, "train_target": self.target,
                "live_stride": self.live_stride}

    def recalibrate(self, model: NeuralRecon, n_batches: int, rng: np.random.Generator) -> int:
        """BatchNorm statistics from ``n_batches`` training fragments: one or two integrations from an empty scene.

        Not the default (the loss on training batches): that would run whole episodes, the
        live-GT fusion and G- included; the statistics are those of the G+ fragment pass the
        shipped weights were re-estimated with (docs/neuralrecon.md). Counts fragments, not
        episodes, so the last sample may add one over ``n_batches``. Returns the BatchNorm layers.
        """
        if n_batches <= 0:
            return 0
        used = 0
        with batchnorm_recalibration(model) as n_layers:
            while used < n_batches:
                scene = self.scenes[int(rng.integers(len(self.scenes)))]
                state = model.new_state()
                k = int(rng.integers(len(scene.integrations)))
                for i in scene.integrations[max(0, k - 1): k + 1]:
                    call = scene.trace[i]
                    frames = [scene.cache.frame(j) for j in call.frames]
                    model.process_fragment(state, torch.from_numpy(np.stack([f.image for f in frames])),
                                           np.stack([f.intrinsics for f in frames]), call.poses)
                    used += 1
        return n_layers

    def finish(self, model: NeuralRecon, out_dir: Path) -> dict[str, Any]:
        return {**self.counts(), "prep_seconds": round(self.prep_seconds, 1)}


def export_weights(final: str | Path, dest: str | Path) -> Path:
    """A float16 copy of a ``final.pt`` (the core's :func:`~livepose.core.training.export_weights`; ``export=`` does it too)."""
    from livepose.core.training import export_weights as core_export

    return core_export(Path(final), Path(dest), NeuralReconRecipe.export_dtype)
