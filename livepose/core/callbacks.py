"""The per-step callback API of ``livepose run`` (:func:`livepose.core.runner.run_online`).

A viewer, a progress reporter, a plugin or a script watches a run by passing objects
with any of these methods (subclass :class:`RunCallback`, whose methods do nothing)::

    class Printer(RunCallback):
        def on_checkpoint(self, ctx, t, row):
            print(t, row["fscore"], len(ctx.session.keyframes))

    run_online(cfg, out_dir, callbacks=[Printer()])

A plugin adds its own to every ``livepose run`` through the ``run_callbacks(cfg)`` hook
(docs/plugin_hooks.md).

Calls, in order: ``on_run_start(ctx)`` once the dataset, stream, method and evaluator
are set up (and a resumed state is loaded), ``on_step(ctx, t, events)`` after every
time step, ``on_checkpoint(ctx, t, row)`` after each scored (or unscored) checkpoint,
``on_run_end(ctx, metrics)`` after metrics.json is written. Callbacks run in the
run's thread; what they raise stops the run (a test kills a run that way), so a
callback that must never stop it catches its own errors. A callback must not change
the session: reading ``ctx.session.mesh()`` and poses is fine.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np

from livepose.core.scheduler.events import Event

__all__ = ["RunCallback", "RunContext", "BundleChange"]


@dataclass(frozen=True)
class BundleChange:
    """What one event of the current step did to a bundle's poses.

    Attributes:
        event: the scheduler's event (``new``, ``update`` or ``skipped``).
        views: the frame indices the pose arrays refer to, in order.
        stale_poses: (V, 4, 4) camera-to-world poses the bundle was integrated with before
            this step (None for ``new``).
        new_poses: (V, 4, 4) poses it is integrated with after this step; for ``skipped``,
            the current estimates it was *not* moved to.
    """

    event: Event
    views: list[int]
    stale_poses: Optional[np.ndarray]
    new_poses: Optional[np.ndarray]


@dataclass
class RunContext:
    """What a callback can look at (read only).

    Attributes:
        cfg: the composed run config.
        out_dir: the run folder (where the final files land).
        dataset: the replayed dataset (gravity-aligned when the run aligns it).
        session: the :class:`~livepose.core.scheduler.OnlineSession`: ``current_poses()``,
            ``keyframes``, ``bundles``, ``mesh()``.
        evaluator: the :class:`~livepose.core.evaluation.OnlineEvaluator` (``gt_mesh()`` is the
            live ground truth of the latest checkpoint), or None when ``eval.enabled`` is false.
        method: the method's registry name; strategy: the strategy's.
        n_frames: frames the run replays; start_t: the first time step of this process
            (> 0 after a resume).
        fingerprint: the run's config fingerprint (docs/scheduler.md).
        changes: the current step's events as :class:`BundleChange`, with stale and new poses.
        rows: the checkpoint rows so far (what checkpoints.csv holds).
    """

    cfg: Any
    out_dir: Path
    dataset: Any
    session: Any
    evaluator: Any
    method: str
    strategy: str
    n_frames: int
    start_t: int
    fingerprint: str
    changes: list[BundleChange] = field(default_factory=list)
    rows: list[dict[str, Any]] = field(default_factory=list)


class RunCallback:
    """Base class of run callbacks: every hook is a no-op; override the ones you need."""

    def on_run_start(self, ctx: RunContext) -> None:
        """The run is set up and about to replay time step ``ctx.start_t``."""

    def on_step(self, ctx: RunContext, t: int, events: list[Event]) -> None:
        """Time step ``t`` is done; ``events`` are the scheduler's (``ctx.changes`` adds their poses)."""

    def on_checkpoint(self, ctx: RunContext, t: int, row: dict[str, Any]) -> None:
        """Time step ``t`` was a checkpoint; ``row`` is its checkpoints.csv row (metrics None when unscored)."""

    def on_run_end(self, ctx: RunContext, metrics: dict[str, Any]) -> None:
        """metrics.json is written; ``metrics`` is its content."""


class StepFunction(RunCallback):
    """Adapts the old ``run_online(..., on_step=f)`` argument: ``f(t, events)`` after every step."""

    def __init__(self, function) -> None:
        self.function = function

    def on_step(self, ctx: RunContext, t: int, events: list[Event]) -> None:
        self.function(t, events)
