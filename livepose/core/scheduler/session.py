"""The live session: keyframes, bundles and pose updates between a SLAM system and a method.

A live SLAM system (or ``livepose run``'s dataset replay) drives a session:

    session = OnlineSession(parts, "deintegrate", {"update_threshold_m": 0.45})
    for each new frame:
        session.add_frame(frame, pose)            # its own online estimate (may be lost)
        session.update_poses({i: pose_i, ...})    # corrections SLAM issued for earlier frames
        events = session.step()                   # keyframes -> bundles -> updates
        if any(e.integrated for e in events): evaluate session.mesh()

All poses are 4x4 camera-to-world matrices in metres with OpenCV camera axes; a pose
with a non-finite coefficient (or ``None``) means tracking is lost for that frame.

The session keeps, for every bundle, the exact poses each of its views sits in the
reconstruction with (the *integrated record*), so a stale bundle can be de-integrated
exactly even after :meth:`save` / :meth:`load`.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence, Union

import numpy as np

from livepose.core.errors import ConfigError, DataFormatError, LiveposeError
from livepose.core.interfaces import (Bundle, Frame, MethodParts, Reconstruction, check_method_parts, check_reconstruction,
                                       pose_is_valid, stack_poses)
from livepose.core.scheduler.events import Event
from livepose.core.scheduler.filter import FilterConfig, rotation_angle, centre_distance, view_distance
from livepose.core.scheduler.strategies import PlannedUpdate, Strategy, make_strategy

__all__ = ["OnlineSession", "BundleRecord", "LazyFrame"]

_FORMAT = "livepose-session-1"


@dataclass
class BundleRecord:
    """The scheduler's memory of one bundle.

    Attributes:
        bundle_id: stable id, in creation order.
        views: the keyframe indices of the bundle, in capture order.
        contributions: what the reconstruction holds of this bundle: one dict per
            integration, view index -> the camera-to-world pose (4, 4) it was integrated
            with. De-integration removes entries; after ``deintegrate`` there is exactly one.
        reference: view index -> pose the update filter measures against (the poses of
            the last update the filter issued, applied or ignored by the strategy).
        created_t: time step of the ``new`` event.
    """

    bundle_id: int
    views: list[int]
    contributions: list[dict[int, np.ndarray]] = field(default_factory=list)
    reference: dict[int, np.ndarray] = field(default_factory=dict)
    created_t: int = 0

    def integrated_poses(self) -> dict[int, np.ndarray]:
        """View -> the latest pose it is integrated with (the de-integration bundle's poses)."""
        out: dict[int, np.ndarray] = {}
        for contribution in self.contributions:
            out.update(contribution)
        return out


class LazyFrame:
    """A frame that is read only if it becomes a keyframe (most frames are not).

    ``LazyFrame(index, load)``: ``load()`` returns the :class:`Frame` ``index``; a dataset
    replay passes ``lambda: dataset[t]`` so non-keyframes are never decoded or rendered.
    """

    def __init__(self, index: int, load: Callable[[], Frame]) -> None:
        self.index = int(index)
        self._load = load

    def load(self) -> Frame:
        frame = self._load()
        if not isinstance(frame, Frame) or frame.index != self.index:
            raise ValueError(f"LazyFrame {self.index}: the loader returned {frame!r:.80}, not Frame {self.index}")
        return frame


def _as_pose(pose: Any, what: str) -> np.ndarray:
    """A (4, 4) float64 camera-to-world pose; ``None`` and non-finite entries mean lost."""
    if pose is None:
        return np.full((4, 4), np.nan)
    arr = np.asarray(pose, dtype=np.float64)
    if arr.shape != (4, 4):
        raise ValueError(f"{what}: expected a 4x4 camera-to-world matrix (or None for lost), got shape {tuple(arr.shape)}")
    return arr.copy()


class _Timer:
    """Accumulates wall time of the method's work (integrate / de-integrate / rebuild)."""

    def __init__(self) -> None:
        self.seconds = 0.0

    def __enter__(self) -> "_Timer":
        self._start = time.perf_counter()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.seconds += time.perf_counter() - self._start


class OnlineSession:
    """Online reconstruction that follows pose updates (see the module docstring).

    Args:
        method_parts: what a method's ``build`` returned (reconstruction factory,
            integrator, optional de-integrator).
        strategy: a :class:`Strategy`, a registered strategy name, or a ``strategy``
            config node.
        filter_cfg: a :class:`FilterConfig`, or a mapping / ``filter`` node of its fields.
    """

    def __init__(self, method_parts: MethodParts, strategy: Any = "deintegrate", filter_cfg: Any = None) -> None:
        name = str(getattr(method_parts, "info", {}).get("name", "the method")) if isinstance(
            getattr(method_parts, "info", None), dict) else "the method"
        self.parts = check_method_parts(method_parts, name)  # parts that do not subclass the interfaces: refused here
        self.strategy: Strategy = make_strategy(strategy)
        self.strategy.check(method_parts)
        self.filter = FilterConfig.from_cfg(filter_cfg)
        self.reconstruction: Reconstruction = check_reconstruction(method_parts.new_reconstruction(), name)
        self.t = -1
        self._poses: dict[int, np.ndarray] = {}
        self._last_added = -1
        self._pending: list[Union[Frame, LazyFrame]] = []
        self._frames: dict[int, Frame] = {}
        self._keyframes: list[int] = []
        self._keyframe_pose_at_selection: Optional[np.ndarray] = None
        self._unbundled: list[int] = []
        #: lost tracking as the method would have seen it frame by frame: the current run of
        #: frames with a lost pose, the longest run since the last keyframe, and per keyframe
        #: the longest run before it (only runs > 0; new bundles carry them in meta)
        self._lost_run = 0
        self._longest_lost_run = 0
        self._lost_before: dict[int, int] = {}
        self._bundles: dict[int, BundleRecord] = {}
        self._timer = _Timer()
        self.counts = {"new": 0, "update": 0, "skipped": 0}
        self._mesh: Optional[tuple[Reconstruction, Any]] = None  # (the reconstruction, its mesh) until it changes

    # ------------------------------------------------------------------ inputs

    def add_frame(self, frame: Union[Frame, LazyFrame], pose: Any) -> None:
        """Queue a new frame with its online estimate (4x4 camera-to-world; None/non-finite = lost).

        Frames must arrive in capture order (strictly increasing ``frame.index``). The
        keyframe decision is taken at the next :meth:`step`, on the then current estimate;
        only keyframes are kept (a :class:`LazyFrame` is loaded only then).
        """
        if not isinstance(frame, (Frame, LazyFrame)):
            raise TypeError(f"add_frame: expected a livepose Frame or LazyFrame, got {type(frame).__name__}")
        if frame.index <= self._last_added:
            raise ValueError(
                f"add_frame: frames must arrive in capture order; got frame {frame.index} after frame {self._last_added}"
            )
        self._poses[int(frame.index)] = _as_pose(pose, f"add_frame: pose of frame {frame.index}")
        self._last_added = int(frame.index)
        self._pending.append(frame)

    def update_poses(self, poses: Mapping[int, Any]) -> None:
        """Set the current estimate of earlier frames: {frame index: 4x4 camera-to-world or None (lost)}."""
        for index, pose in poses.items():
            index = int(index)
            if index < 0:
                raise ValueError(f"update_poses: frame index must be >= 0, got {index}")
            self._poses[index] = _as_pose(pose, f"update_poses: pose of frame {index}")

    # ------------------------------------------------------------------ outputs

    def current_poses(self, n: Optional[int] = None) -> np.ndarray:
        """(n, 4, 4) current camera-to-world estimate of frames 0..n-1 (NaN where lost or unknown).

        ``n`` defaults to one past the newest added frame.
        """
        n = self._last_added + 1 if n is None else int(n)
        out = np.full((max(n, 0), 4, 4), np.nan)
        for index, pose in self._poses.items():
            if index < n:
                out[index] = pose
        return out

    def mesh(self):
        """The reconstruction's current surface (``trimesh.Trimesh``, world coordinates, metres).

        Extracted once until the reconstruction changes (a step with events, a load): the
        evaluator, a viewer and the final export share it (do not modify it; copy it first).
        """
        if self._mesh is None or self._mesh[0] is not self.reconstruction:
            self._mesh = (self.reconstruction, self.reconstruction.extract_mesh())
        return self._mesh[1]

    @property
    def keyframes(self) -> list[int]:
        return list(self._keyframes)

    @property
    def bundles(self) -> dict[int, BundleRecord]:
        return self._bundles

    def keyframe(self, index: int) -> Frame:
        """The kept :class:`Frame` of keyframe ``index`` (read once; viewers show it without reading it again)."""
        try:
            return self._frames[int(index)]
        except KeyError:
            raise KeyError(f"frame {index} is no keyframe of this session") from None

    @property
    def n_keyframes(self) -> int:
        return len(self._keyframes)

    def memory_bytes(self) -> int:
        """Bytes of the method's state plus the stored keyframes (images, depth)."""
        frames = 0
        for frame in self._frames.values():
            frames += frame.image.nbytes + (frame.depth.nbytes if frame.depth is not None else 0)
        return int(self.reconstruction.memory_bytes()) + frames

    # ------------------------------------------------------------------ the step

    def step(self) -> list[Event]:
        """Advance one time step: select keyframes, integrate full bundles, apply updates.

        Returns the events of this step, ``new`` events first, then updates (largest
        distance first) and skipped updates.
        """
        self.t += 1
        events: list[Event] = []
        for frame in self._pending:
            self._consider_keyframe(frame)
        self._pending = []
        while len(self._unbundled) >= self.filter.bundle_size:
            views, self._unbundled = self._unbundled[: self.filter.bundle_size], self._unbundled[self.filter.bundle_size :]
            events.append(self._new_bundle(views))
        events.extend(self._updates())
        for event in events:
            self.counts[event.kind] += 1
        if events:  # the strategy ran: whatever it did to the reconstruction, the mesh is extracted again
            self._mesh = None
        return events

    def _valid_pose(self, index: int) -> Optional[np.ndarray]:
        pose = self._poses.get(index)
        return pose if pose is not None and pose_is_valid(pose) else None

    def _consider_keyframe(self, frame: Union[Frame, LazyFrame]) -> None:
        """Keyframe when the camera moved >= keyframe_translation_m or turned >= keyframe_rotation_deg.

        Compared with the previous keyframe's current estimate (its pose at selection when
        that estimate is lost now); a frame whose own estimate is lost is never selected.
        """
        pose = self._valid_pose(frame.index)
        if pose is None:
            self._lost_run += 1
            self._longest_lost_run = max(self._longest_lost_run, self._lost_run)
            return
        self._lost_run = 0
        if self._keyframes:
            ref = self._valid_pose(self._keyframes[-1])
            if ref is None:
                ref = self._keyframe_pose_at_selection
            moved = centre_distance(ref, pose) >= self.filter.keyframe_translation_m
            turned = math.degrees(rotation_angle(ref, pose)) >= self.filter.keyframe_rotation_deg
            if not (moved or turned):
                return
        self._keyframes.append(int(frame.index))
        if self._longest_lost_run:
            self._lost_before[int(frame.index)] = self._longest_lost_run
        self._longest_lost_run = 0
        self._keyframe_pose_at_selection = pose.copy()
        self._frames[int(frame.index)] = frame.load() if isinstance(frame, LazyFrame) else frame
        self._unbundled.append(int(frame.index))

    def _bundle(self, bundle_id: int, poses: Mapping[int, np.ndarray], meta: Optional[dict] = None) -> Bundle:
        views = sorted(poses)
        return Bundle(bundle_id, [self._frames[v] for v in views], stack_poses([poses[v] for v in views]), meta or {})

    def _current_views(self, record: BundleRecord) -> dict[int, np.ndarray]:
        out = {}
        for v in record.views:
            pose = self._valid_pose(v)
            if pose is not None:
                out[v] = pose.copy()
        return out

    def _new_bundle(self, views: list[int]) -> Event:
        bundle_id = len(self._bundles)
        record = BundleRecord(bundle_id=bundle_id, views=list(views), created_t=self.t)
        self._bundles[bundle_id] = record
        current = self._current_views(record)
        record.reference = {v: p.copy() for v, p in current.items()}
        start = self._timer.seconds
        lost_before = {v: self._lost_before[v] for v in views if v in self._lost_before}
        bundle = self._bundle(bundle_id, current, {"lost_frames_before": lost_before} if lost_before else None)
        self.strategy.integrate_new(_Context(self), bundle)
        latency = self._timer.seconds - start
        meta = {"lost": [v for v in views if v not in current]} if len(current) < len(views) else {}
        return Event(self.t, "new", bundle_id, list(views), 0.0, 1000.0 * latency, meta)

    def _plan(self, record: BundleRecord) -> Optional[tuple[float, dict[str, list[int]]]]:
        """(distance, lost/regained views) when ``record`` needs an update, else None."""
        distance = 0.0
        lost, regained = [], []
        for v in record.views:
            pose = self._valid_pose(v)
            ref = record.reference.get(v)
            if ref is not None:
                if pose is None:
                    lost.append(v)
                else:
                    distance += view_distance(ref, pose, self.filter.rotation_weight_m_per_rad)
            elif pose is not None:
                regained.append(v)
        crossed = distance > 0.0 and distance >= self.filter.update_threshold_m
        if not (crossed or lost or regained):
            return None
        meta = {}
        if lost:
            meta["lost"] = lost
        if regained:
            meta["regained"] = regained
        return distance, meta

    def _updates(self) -> list[Event]:
        candidates = []
        for record in self._bundles.values():
            if record.created_t == self.t:
                continue
            plan = self._plan(record)
            if plan is not None:
                candidates.append((plan[0], record.bundle_id, plan[1]))
        candidates.sort(key=lambda c: (-c[0], c[1]))
        cap = self.filter.max_updates_per_step
        if not self.strategy.applies_updates:
            chosen, carried, reason = [], candidates, "strategy"
        elif cap is None:
            chosen, carried, reason = candidates, [], "cap"
        else:
            chosen, carried, reason = candidates[:cap], candidates[cap:], "cap"

        events: list[Event] = []
        planned: list[PlannedUpdate] = []
        for distance, bundle_id, meta in chosen:
            record = self._bundles[bundle_id]
            planned.append(
                PlannedUpdate(
                    bundle_id,
                    stale=self._bundle(bundle_id, record.integrated_poses()),
                    current=self._bundle(bundle_id, self._current_views(record)),
                    distance=distance,
                )
            )
        latencies = self._apply(planned)
        for (distance, bundle_id, meta), latency in zip(chosen, latencies):
            record = self._bundles[bundle_id]
            record.reference = self._current_views(record)
            events.append(Event(self.t, "update", bundle_id, list(record.views), distance, 1000.0 * latency, meta))
        for distance, bundle_id, meta in carried:
            record = self._bundles[bundle_id]
            if reason == "strategy":  # the filter issued it; the strategy chose to ignore it
                record.reference = self._current_views(record)
            events.append(Event(self.t, "skipped", bundle_id, list(record.views), distance, 0.0, {**meta, "reason": reason}))
        return events

    def _apply(self, planned: list[PlannedUpdate]) -> list[float]:
        """Run the strategy; seconds of method work per update.

        A batched strategy (``from_scratch``) does the work of all of the step's updates at
        once, and none of them is in the reconstruction before all of it is done, so each of
        them gets the whole batch time as its latency.
        """
        if not planned:
            return []
        ctx = _Context(self)
        if self.strategy.batched:
            start = self._timer.seconds
            self.strategy.apply_updates(ctx, planned)
            return [self._timer.seconds - start] * len(planned)
        out = []
        for update in planned:
            start = self._timer.seconds
            self.strategy.apply_updates(ctx, [update])
            out.append(self._timer.seconds - start)
        return out

    # ------------------------------------------------------------------ method work (timed)

    def _integrate(self, bundle: Bundle) -> None:
        if len(bundle) == 0:
            return
        self._mesh = None
        with self._timer:
            self.parts.integrator.integrate(self.reconstruction, bundle)
        self._bundles[bundle.bundle_id].contributions.append(
            {f.index: p.copy() for f, p in zip(bundle.frames, bundle.poses)}
        )

    def _deintegrate(self, bundle: Bundle) -> None:
        if len(bundle) == 0:
            return
        if self.parts.deintegrator is None:
            raise ConfigError(f"strategy {self.strategy.name!r} de-integrates, but the method has no de-integrator")
        self._mesh = None
        with self._timer:
            self.parts.deintegrator.deintegrate(self.reconstruction, bundle)
        record = self._bundles[bundle.bundle_id]
        for frame, pose in zip(bundle.frames, bundle.poses):
            for contribution in reversed(record.contributions):
                old = contribution.get(frame.index)
                if old is not None and np.array_equal(old, pose):
                    del contribution[frame.index]
                    break
        record.contributions = [c for c in record.contributions if c]

    def _rebuild(self, moved: Optional[Sequence[Bundle]] = None) -> None:
        """A fresh reconstruction with every bundle once: at its current poses (``moved`` None),
        or the ``moved`` bundles as given and the others at the poses they are integrated with."""
        given = {b.bundle_id: b for b in moved} if moved is not None else None
        with self._timer:
            self.reconstruction = self.parts.new_reconstruction()
        for record in self._bundles.values():
            if given is None:
                bundle = self._bundle(record.bundle_id, self._current_views(record))
            elif record.bundle_id in given:
                bundle = given[record.bundle_id]
            else:
                bundle = self._bundle(record.bundle_id, record.integrated_poses())
            record.contributions = []
            self._integrate(bundle)

    # ------------------------------------------------------------------ checkpoint / resume

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue exactly where this session is (see :meth:`save`).

        Plain values, numpy arrays and whatever the method's ``Reconstruction.state_dict()``
        holds (frames are stored as dicts of their fields), so it can be written by
        :func:`livepose.core.statefile.write_state`.
        """
        return {
            "format": _FORMAT,
            "strategy": self.strategy.name,
            "filter": self.filter.to_dict(),
            "t": self.t,
            "poses": {int(k): v.copy() for k, v in self._poses.items()},
            "last_added": self._last_added,
            "pending": [_frame_state(f.load() if isinstance(f, LazyFrame) else f) for f in self._pending],
            "frames": {int(k): _frame_state(f) for k, f in self._frames.items()},
            "keyframes": list(self._keyframes),
            "keyframe_pose_at_selection": self._keyframe_pose_at_selection,
            "unbundled": list(self._unbundled),
            "lost_run": self._lost_run,
            "longest_lost_run": self._longest_lost_run,
            "lost_before": dict(self._lost_before),
            "bundles": [
                {
                    "bundle_id": r.bundle_id,
                    "views": list(r.views),
                    "contributions": [dict(c) for c in r.contributions],
                    "reference": dict(r.reference),
                    "created_t": r.created_t,
                }
                for r in self._bundles.values()
            ],
            "counts": dict(self.counts),
            "method_seconds": self._timer.seconds,
            "reconstruction": self.reconstruction.state_dict(),
        }

    def load_state_dict(self, state: Mapping[str, Any], source: str = "session state") -> None:
        """Restore :meth:`state_dict`; the strategy and filter must match this session's.

        A malformed state (a missing entry, a value of the wrong kind) is a
        :class:`DataFormatError` naming ``source``; this session is left unchanged then
        unless the method's own ``load_state_dict`` failed half-way.
        """
        if not isinstance(state, Mapping) or state.get("format") != _FORMAT:
            raise DataFormatError(f"{source}: not a livepose session checkpoint (expected format {_FORMAT!r})")
        missing = [k for k in _STATE_KEYS if k not in state]
        if missing:
            raise DataFormatError(f"{source}: the session checkpoint lacks {missing}")
        if state["strategy"] != self.strategy.name:
            raise ConfigError(
                f"{source}: saved with strategy={state['strategy']}, but this session uses strategy={self.strategy.name}"
            )
        if state["filter"] != self.filter.to_dict():
            raise ConfigError(f"{source}: saved with filter {state['filter']}, but this session uses {self.filter.to_dict()}")
        try:
            restored = _restore(state)
        except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
            raise DataFormatError(f"{source}: malformed session checkpoint ({type(exc).__name__}: {exc})") from None
        reconstruction = self.parts.new_reconstruction()
        try:
            reconstruction.load_state_dict(state["reconstruction"])
        except LiveposeError:
            raise
        except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
            raise DataFormatError(
                f"{source}: the method's reconstruction state does not load ({type(exc).__name__}: {exc})"
            ) from None
        self._timer.seconds = restored.pop("_method_seconds")
        for name, value in restored.items():
            setattr(self, name, value)
        self.reconstruction = reconstruction
        self._mesh = None

    def save(self, path: str | os.PathLike) -> Path:
        """Write the session (reconstruction state, poses, keyframes, integrated-pose records) to ``path``.

        The file is a livepose state file (:mod:`livepose.core.statefile`: safetensors arrays
        and a JSON structure, never a pickle), written to a temporary file first and then
        renamed, so a kill never leaves half a checkpoint.
        """
        from livepose.core.statefile import write_state

        return write_state(path, self.state_dict(), kind="session")

    def load(self, path: str | os.PathLike) -> "OnlineSession":
        """Continue from a :meth:`save` file (same method, strategy and filter). Returns self.

        Only livepose state files are read; an old pickled checkpoint is refused with a
        :class:`DataFormatError`, because reading a pickle can run code.
        """
        from livepose.core.statefile import read_state

        state = read_state(path, kind="session", what="session checkpoint")
        self.load_state_dict(state, source=str(path))
        return self

    @property
    def method_seconds_total(self) -> float:
        """Wall time spent in the method's integrate / de-integrate / rebuild so far."""
        return self._timer.seconds


_STATE_KEYS = ("strategy", "filter", "t", "poses", "last_added", "pending", "frames", "keyframes",
               "keyframe_pose_at_selection", "unbundled", "bundles", "counts", "method_seconds", "reconstruction")
_FRAME_FIELDS = ("index", "image", "intrinsics", "depth", "gt_pose", "name")


def _frame_state(frame: Frame) -> dict[str, Any]:
    """A stored keyframe as a dict of its fields (what a state file can hold)."""
    return {name: getattr(frame, name) for name in _FRAME_FIELDS}


def _frame_from_state(value: Any) -> Frame:
    if isinstance(value, Frame):  # an in-memory state_dict of an older livepose
        return value
    if not isinstance(value, Mapping) or set(value) != set(_FRAME_FIELDS):
        raise ValueError(f"a stored frame must have the fields {list(_FRAME_FIELDS)}, got {sorted(value) if isinstance(value, Mapping) else type(value).__name__}")
    optional = lambda v, dtype: None if v is None else np.asarray(v, dtype=dtype)  # noqa: E731
    return Frame(index=int(value["index"]), image=np.asarray(value["image"]), intrinsics=np.asarray(value["intrinsics"], np.float64),
                 depth=optional(value["depth"], None), gt_pose=optional(value["gt_pose"], np.float64), name=str(value["name"]))


def _restore(state: Mapping[str, Any]) -> dict[str, Any]:
    """The session attributes a state dict gives (checked; raises on anything malformed)."""
    def pose(v: Any) -> np.ndarray:
        arr = np.asarray(v, dtype=np.float64)
        if arr.shape != (4, 4):
            raise ValueError(f"a stored pose must be 4x4, got shape {arr.shape}")
        return arr

    def pose_map(m: Any) -> dict[int, np.ndarray]:
        return {int(k): pose(v) for k, v in dict(m).items()}

    selection = state["keyframe_pose_at_selection"]
    bundles = {}
    for b in state["bundles"]:
        record = BundleRecord(
            bundle_id=int(b["bundle_id"]),
            views=[int(v) for v in b["views"]],
            contributions=[pose_map(c) for c in b["contributions"]],
            reference=pose_map(b["reference"]),
            created_t=int(b["created_t"]),
        )
        bundles[record.bundle_id] = record
    return {
        "t": int(state["t"]),
        "_poses": pose_map(state["poses"]),
        "_last_added": int(state["last_added"]),
        "_pending": [_frame_from_state(f) for f in state["pending"]],
        "_frames": {int(k): _frame_from_state(f) for k, f in dict(state["frames"]).items()},
        "_keyframes": [int(k) for k in state["keyframes"]],
        "_keyframe_pose_at_selection": None if selection is None else pose(selection),
        "_unbundled": [int(k) for k in state["unbundled"]],
        # absent in checkpoints saved before lost runs were tracked
        "_lost_run": int(state.get("lost_run", 0)),
        "_longest_lost_run": int(state.get("longest_lost_run", 0)),
        "_lost_before": {int(k): int(v) for k, v in dict(state.get("lost_before") or {}).items()},
        "_bundles": bundles,
        "counts": {str(k): int(v) for k, v in dict(state["counts"]).items()},
        "_method_seconds": float(state["method_seconds"]),
    }


class _Context:
    """The :class:`~livepose.core.scheduler.strategies.StrategyContext` a session hands to its strategy."""

    def __init__(self, session: OnlineSession) -> None:
        self._session = session
        self.parts = session.parts

    @property
    def reconstruction(self) -> Reconstruction:
        return self._session.reconstruction

    def integrate(self, bundle: Bundle) -> None:
        self._session._integrate(bundle)

    def deintegrate(self, bundle: Bundle) -> None:
        self._session._deintegrate(bundle)

    def rebuild(self, moved: Optional[Sequence[Bundle]] = None) -> None:
        self._session._rebuild(moved)
