"""Pose-update strategies (``strategy=``): what to do when SLAM moved an integrated bundle.

A strategy touches the method only through a :class:`StrategyContext`, which the
session implements: ``integrate`` (F+), ``deintegrate`` (F-) and ``rebuild`` (a fresh
reconstruction with every bundle at its current poses). The context times that work, so
latency is measured the same way for every strategy and every method.

Plugins add strategies by returning :class:`~livepose.core.specs.StrategySpec` objects
from ``register_strategies``; ``factory(cfg)`` gets the composed ``strategy`` node.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any, Mapping, Optional, Protocol, Sequence

from livepose.core.errors import ConfigError
from livepose.core.interfaces import Bundle, MethodParts
from livepose.core.specs import StrategySpec

__all__ = [
    "Strategy",
    "StrategyContext",
    "PlannedUpdate",
    "NoUpdates",
    "Reintegrate",
    "Deintegrate",
    "FromScratch",
    "PerfectDeintegrate",
    "strategy_specs",
    "make_strategy",
]


@dataclass
class PlannedUpdate:
    """One bundle whose poses moved past the filter's threshold.

    Attributes:
        bundle_id: the bundle.
        stale: the views as they are in the reconstruction, with the camera-to-world
            poses they were integrated with (the de-integration bundle B_old).
        current: the views whose current estimate is valid, with those poses (the
            re-integration bundle B_new). Views whose pose is lost are absent.
        distance: the update distance in metres.
    """

    bundle_id: int
    stale: Bundle
    current: Bundle
    distance: float


class StrategyContext(Protocol):
    """The session's side of a strategy: the only way a strategy reaches the method."""

    parts: MethodParts

    def integrate(self, bundle: Bundle) -> None:
        """F+ into the session's reconstruction (an empty bundle is a no-op)."""

    def deintegrate(self, bundle: Bundle) -> None:
        """F- from the session's reconstruction (an empty bundle is a no-op)."""

    def rebuild(self, moved: Optional[Sequence[Bundle]] = None) -> None:
        """Replace the reconstruction by a new one holding every bundle once.

        ``moved`` None: every bundle at its current poses. Otherwise the bundles in
        ``moved`` with those views and poses, every other bundle at the poses it is
        integrated with now.
        """


class Strategy(abc.ABC):
    """How integrated bundles follow pose updates.

    Attributes:
        name: the ``strategy.name`` value.
        applies_updates: False for a strategy that ignores updates; the session then logs
            them as ``skipped`` without calling :meth:`apply_updates`.
        batched: True when :meth:`apply_updates` should get all of a step's updates in
            one call (``from_scratch`` rebuilds once per step); each of them then
            gets the whole call's time as its latency. Otherwise it gets one update per call, timed one by one.

    The session records what the method holds from the context calls themselves, so a
    strategy never has to book-keep the integrated poses.
    """

    name: str = ""
    applies_updates: bool = True
    batched: bool = False

    def check(self, parts: MethodParts) -> None:
        """Raise :class:`ConfigError` when this strategy cannot drive ``parts``."""

    def integrate_new(self, ctx: StrategyContext, bundle: Bundle) -> None:
        """A new bundle: F+ for every strategy shipped with livepose."""
        ctx.integrate(bundle)

    @abc.abstractmethod
    def apply_updates(self, ctx: StrategyContext, updates: Sequence[PlannedUpdate]) -> None:
        """Apply this time step's updates (already capped and ordered by the filter)."""


class NoUpdates(Strategy):
    """Integrate new bundles, ignore every pose update (the lower bound)."""

    name = "no_updates"
    applies_updates = False

    def apply_updates(self, ctx: StrategyContext, updates: Sequence[PlannedUpdate]) -> None:  # pragma: no cover
        raise AssertionError("no_updates never applies updates")


class Reintegrate(Strategy):
    """Integrate the bundle again at its new poses, leaving the stale contribution in (naive)."""

    name = "reintegrate"

    def apply_updates(self, ctx: StrategyContext, updates: Sequence[PlannedUpdate]) -> None:
        for update in updates:
            ctx.integrate(update.current)


class Deintegrate(Strategy):
    """R <- F+(F-(R, B_old), B_new): the paper's method; needs a de-integrator."""

    name = "deintegrate"

    def check(self, parts: MethodParts) -> None:
        if parts.deintegrator is None:
            method = parts.info.get("name", "the selected method")
            raise ConfigError(
                f"strategy=deintegrate needs a method that can de-integrate, but {method!r} has no "
                "de-integrator (MethodParts.deintegrator is None); pick strategy=reintegrate, "
                "strategy=from_scratch or strategy=no_updates"
            )

    def apply_updates(self, ctx: StrategyContext, updates: Sequence[PlannedUpdate]) -> None:
        for update in updates:
            ctx.deintegrate(update.stale)
            ctx.integrate(update.current)


class FromScratch(Strategy):
    """On any update, rebuild the whole reconstruction from all bundles at their current poses.

    The upper bound on accuracy; its cost grows with the number of bundles (slow on purpose).
    """

    name = "from_scratch"
    batched = True

    def apply_updates(self, ctx: StrategyContext, updates: Sequence[PlannedUpdate]) -> None:
        if updates:
            ctx.rebuild()


class PerfectDeintegrate(Strategy):
    """What an exact de-integrator would give with the same updates: a rebuild in which the
    updated bundles sit at their new poses and every other bundle stays at the poses it
    was integrated with.

    Why: ``from_scratch`` also moves every bundle whose poses changed below the filter's
    threshold, so its gap to ``deintegrate`` mixes the filter with the de-integrator's
    error. This rebuild has ``deintegrate``'s pose state exactly (for a linear method the
    two give the same volume), so its gap to ``deintegrate`` is the de-integrator's error
    alone. As slow as ``from_scratch``.
    """

    name = "perfect_deintegrate"
    batched = True

    def apply_updates(self, ctx: StrategyContext, updates: Sequence[PlannedUpdate]) -> None:
        if updates:
            ctx.rebuild([u.current for u in updates])


_BUILTIN: dict[str, tuple[type[Strategy], str]] = {
    "no_updates": (NoUpdates, "integrate new bundles only; pose updates are ignored (lower bound)"),
    "reintegrate": (Reintegrate, "integrate updated bundles again without removing the stale contribution"),
    "deintegrate": (Deintegrate, "de-integrate the stale bundle, re-integrate it at its new poses (the paper)"),
    "from_scratch": (FromScratch, "rebuild everything at current poses on every update (upper bound, slow)"),
    "perfect_deintegrate": (PerfectDeintegrate, "rebuild with deintegrate's poses: updated bundles at new poses, "
                                                "the rest as integrated (exact de-integration, slow)"),
}


def _factory(cls: type[Strategy]):
    def factory(cfg: Optional[Mapping[str, Any]] = None) -> Strategy:
        return cls()

    return factory


def strategy_specs() -> list[StrategySpec]:
    """The five strategies livepose ships, for the core plugin's ``register_strategies``."""
    return [StrategySpec(name=name, description=text, factory=_factory(cls)) for name, (cls, text) in _BUILTIN.items()]


def make_strategy(strategy: Any) -> Strategy:
    """A :class:`Strategy` from an instance, a registered name or a ``strategy`` config node."""
    if isinstance(strategy, Strategy):
        return strategy
    from livepose.core import plugins
    from livepose.core.config import get

    if isinstance(strategy, str):
        name, cfg = strategy, {"name": strategy}
    else:
        name, cfg = get(strategy, "name"), strategy
        if not isinstance(name, str):
            raise ConfigError(f"strategy.name: expected a strategy name, got {name!r}")
    made = plugins.get_strategy(name).factory(cfg)
    if not isinstance(made, Strategy):
        raise ConfigError(f"strategy {name!r}: its factory returned {made!r}, not a livepose Strategy")
    if not made.name:
        made.name = name
    return made
