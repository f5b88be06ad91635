"""Dataset readers (``dataset=``). Filled in by the datasets issue."""

from __future__ import annotations


def dataset_specs() -> list:
    """The core datasets' :class:`~livepose.core.specs.DatasetSpec` list."""
    return []
