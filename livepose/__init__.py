"""livepose: online dense 3D reconstruction that follows SLAM pose updates.

Public API for plugin authors: ``hookimpl`` and the method contract.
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
]
