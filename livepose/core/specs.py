"""Small spec records that plugins return from the ``register_*`` hooks.

The behavioural contracts live in :mod:`livepose.core.interfaces` (methods),
:mod:`livepose.core.datasets.base` (datasets), :mod:`livepose.core.posestream.stream`
(pose streams) and :mod:`livepose.core.scheduler.strategies` (strategies); a spec only
names a factory and describes it, so ``livepose plugins`` can list it without building it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping

from livepose.core.interfaces import MethodParts, MethodSpec

__all__ = ["MethodSpec", "MethodParts", "DatasetSpec", "PoseStreamSpec", "StrategySpec"]


def _check_slug(kind: str, name: str) -> None:
    if not name or name != name.strip().lower() or " " in name:
        raise ValueError(f"{kind} name must be a lower-case slug, got {name!r}")


@dataclass(frozen=True)
class DatasetSpec:
    """A dataset reader (the ``dataset=`` group).

    Attributes:
        name: the ``dataset.name`` value (``dvmvs``, ``scannet``, ``synthetic``).
        description: one line: what data, which layout.
        open: takes the composed ``dataset`` config node, returns a
            :class:`livepose.core.datasets.base.Dataset`.
    """

    name: str
    description: str
    open: Callable[[Mapping[str, Any]], Any]

    def __post_init__(self) -> None:
        _check_slug("dataset", self.name)


@dataclass(frozen=True)
class PoseStreamSpec:
    """A source of online pose estimates (the ``posestream=`` group).

    Attributes:
        name: the ``posestream.name`` value (``static``, ``simulated``, ``livepose``).
        description: one line.
        make: ``make(cfg, dataset)`` returns a
            :class:`livepose.core.posestream.stream.PoseStream` for that dataset, or an
            :class:`livepose.core.posestream.online.OnlinePoseStream` (a PoseStream computed
            step by step as the frames arrive; ``livepose run`` steps it, ``posestream=slam``).
    """

    name: str
    description: str
    make: Callable[[Mapping[str, Any], Any], Any]

    def __post_init__(self) -> None:
        _check_slug("pose stream", self.name)


@dataclass(frozen=True)
class StrategySpec:
    """A pose-update strategy (the ``strategy=`` group).

    Attributes:
        name: the ``strategy.name`` value (``deintegrate``, ``no_updates``).
        description: one line.
        factory: ``factory(cfg)`` returns a
            :class:`livepose.core.scheduler.strategies.Strategy`.
    """

    name: str
    description: str
    factory: Callable[[Mapping[str, Any]], Any]

    def __post_init__(self) -> None:
        _check_slug("strategy", self.name)
