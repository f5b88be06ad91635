"""livepose: online dense 3D reconstruction that follows SLAM pose updates.

Public API for plugin authors and scripts: ``hookimpl`` and the method contract
(imported at once); ``TSDFVolume`` (the exact integer TSDF engine), ``OnlineSession``
(the scheduler), ``RunCallback`` / ``RunContext`` / ``BundleChange`` (the per-step
callbacks of ``livepose run``), ``run_online`` and ``TrainRecipe`` / ``TrainContext`` /
``load_final_weights`` (core-owned training of a learned method) are imported on first use, so
``import livepose`` stays light; ``livepose.testing.check_method`` is the conformance check.
"""

from livepose.core.hookspecs import hookimpl
from livepose.core.interfaces import (
    Bundle,
    Deintegrator,
    Frame,
    Integrator,
    MethodParts,
    MethodSpec,
    Reconstruction,
)
from livepose.core.specs import DatasetSpec, PoseStreamSpec, StrategySpec

__version__ = "0.1.0"

#: public names imported on first access (module, attribute)
_LAZY = {
    "TSDFVolume": ("livepose.core.tsdf", "TSDFVolume"),
    "OnlineSession": ("livepose.core.scheduler", "OnlineSession"),
    "RunCallback": ("livepose.core.callbacks", "RunCallback"),
    "RunContext": ("livepose.core.callbacks", "RunContext"),
    "BundleChange": ("livepose.core.callbacks", "BundleChange"),
    "run_online": ("livepose.core.runner", "run_online"),
    "TrainRecipe": ("livepose.core.training.recipe", "TrainRecipe"),
    "TrainContext": ("livepose.core.training.recipe", "TrainContext"),
    "load_final_weights": ("livepose.core.training.recipe", "load_final_weights"),
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'livepose' has no attribute {name!r}")

__all__ = [
    "hookimpl",
    "Bundle",
    "Frame",
    "Reconstruction",
    "Integrator",
    "Deintegrator",
    "MethodParts",
    "MethodSpec",
    "DatasetSpec",
    "PoseStreamSpec",
    "StrategySpec",
    "__version__",
    *_LAZY,
]
