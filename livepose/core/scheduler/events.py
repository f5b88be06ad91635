"""Scheduler events: one line of ``events.jsonl`` each."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, Optional

__all__ = ["Event", "EventKind"]

EventKind = Literal["new", "update", "skipped"]


@dataclass
class Event:
    """What the scheduler did with one bundle at one time step.

    Attributes:
        t: the session's time step (in a dataset replay: the index of the newest frame).
        kind: ``new`` (a bundle integrated for the first time), ``update`` (an integrated
            bundle moved to new poses) or ``skipped`` (an update the filter asked for but
            that was not applied: the strategy ignores updates, or the per-step cap
            carried it over to a later step; ``reason`` says which).
        bundle_id: the bundle.
        frames: frame indices of the bundle's views (all of them, lost ones included).
        update_distance: the summed per-view distance in metres (0 for ``new``).
        latency_ms: wall time of the method's work for this event (0 when skipped).
        meta: ``reason`` for skipped events, ``lost`` / ``regained`` view lists when a view's
            pose was lost or became valid again.
    """

    t: int
    kind: EventKind
    bundle_id: int
    frames: list[int]
    update_distance: float = 0.0
    latency_ms: float = 0.0
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def integrated(self) -> bool:
        """True when the method's state changed (a checkpoint follows)."""
        return self.kind in ("new", "update")

    @property
    def issued(self) -> bool:
        """True when the scheduler issued this bundle to the strategy: ``new``, ``update``, or an
        update the strategy chose to ignore (``skipped``, reason ``strategy``).

        A time step with an issued event is a checkpoint. Counting ignored updates keeps the
        checkpoints of every strategy at the same time steps, because the filter's decisions do
        not depend on the strategy. Without this, ``no_updates`` would never be scored right
        after a loop closure, and its mean would not be comparable with the others.
        """
        return self.kind in ("new", "update") or (self.kind == "skipped" and self.meta.get("reason") == "strategy")

    @property
    def reason(self) -> Optional[str]:
        return self.meta.get("reason")

    def to_dict(self) -> dict[str, Any]:
        out = {
            "t": int(self.t),
            "kind": self.kind,
            "bundle_id": int(self.bundle_id),
            "frames": [int(f) for f in self.frames],
            "update_distance": float(self.update_distance),
            "latency_ms": float(self.latency_ms),
        }
        out.update(self.meta)
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Event":
        base = {"t", "kind", "bundle_id", "frames", "update_distance", "latency_ms"}
        return cls(
            t=int(d["t"]),
            kind=d["kind"],
            bundle_id=int(d["bundle_id"]),
            frames=list(d["frames"]),
            update_distance=float(d.get("update_distance", 0.0)),
            latency_ms=float(d.get("latency_ms", 0.0)),
            meta={k: v for k, v in d.items() if k not in base},
        )
