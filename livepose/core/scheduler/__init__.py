"""Keyframes, bundles, the update filter, strategies and the live session API.

``OnlineSession`` (session.py) is the entry point; ``FilterConfig`` (filter.py) holds the
``filter=`` settings; strategies.py the ``strategy=`` choices; events.py the event records.
"""

from livepose.core.scheduler.events import Event
from livepose.core.scheduler.filter import FilterConfig
from livepose.core.scheduler.session import BundleRecord, LazyFrame, OnlineSession
from livepose.core.scheduler.strategies import PlannedUpdate, Strategy, StrategyContext, make_strategy, strategy_specs

__all__ = [
    "Event",
    "FilterConfig",
    "OnlineSession",
    "BundleRecord",
    "LazyFrame",
    "PlannedUpdate",
    "Strategy",
    "StrategyContext",
    "make_strategy",
    "strategy_specs",
]
