"""Pose-update strategies (``strategy=``). Filled in by the scheduler issue."""

from __future__ import annotations


def strategy_specs() -> list:
    return []
