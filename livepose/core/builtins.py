"""The core plugin: livepose's own datasets, pose streams and strategies.

Registered through the ``livepose`` entry-point group like any other plugin; each
registry's specs come from the subpackage that implements them.
"""

from __future__ import annotations

from livepose.core.hookspecs import hookimpl


@hookimpl
def register_datasets():
    from livepose.core.datasets import dataset_specs

    return dataset_specs()


@hookimpl
def register_posestreams():
    from livepose.core.posestream import posestream_specs

    return posestream_specs()


@hookimpl
def register_strategies():
    from livepose.core.scheduler.strategies import strategy_specs

    return strategy_specs()
