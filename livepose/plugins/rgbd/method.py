"""The RGB-D method: sensor depth fused into a TSDF, de-integrated exactly.

This is BundleFusion's recipe in livepose terms: F+ fuses every frame of a bundle with
its pose; F- fuses the same frames with the stale poses and negative weight. Because
the engine stores integer sums, F- is the exact inverse of F+ (not an approximation).
"""

from __future__ import annotations

from typing import Any, Mapping

from livepose.core.interfaces import Bundle, Deintegrator, Integrator, MethodParts, Reconstruction
from livepose.core.tsdf import TSDFVolume
from livepose.core.validation import node_from_config
from livepose.plugins.rgbd.config import RGBDConfig

__all__ = ["RGBDConfig", "RGBDReconstruction", "RGBDIntegrator", "RGBDDeintegrator", "build"]


class RGBDReconstruction(Reconstruction):
    """The scene state R: one :class:`TSDFVolume` (with colour when configured)."""

    def __init__(self, volume: TSDFVolume) -> None:
        self.volume = volume

    def extract_mesh(self):
        return self.volume.extract_mesh()

    def state_dict(self) -> dict[str, Any]:
        return {"volume": self.volume.state_dict()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.volume.load_state_dict(state["volume"], source="rgbd state 'volume'")

    def memory_bytes(self) -> int:
        return self.volume.memory_bytes()


def _depth_of(frame, bundle: Bundle):
    if frame.depth is None:
        raise ValueError(
            f"method rgbd needs sensor depth, but frame {frame.index} ({frame.name or 'unnamed'}) of bundle "
            f"{bundle.bundle_id} has none; pick a dataset with depth"
        )
    return frame.depth


class RGBDIntegrator(Integrator):
    """F+: fuse every frame of the bundle with its pose (camera-to-world, metres, OpenCV axes)."""

    def __init__(self, weight: float = 1.0, color: bool = True) -> None:
        self.weight = weight
        self.color = color

    def integrate(self, reconstruction: Reconstruction, bundle: Bundle) -> None:
        vol = reconstruction.volume  # type: ignore[attr-defined]
        for frame, pose in zip(bundle.frames, bundle.poses):
            vol.integrate(_depth_of(frame, bundle), frame.intrinsics, pose, weight=self.weight,
                          color=frame.image if self.color else None)


class RGBDDeintegrator(Deintegrator):
    """F-: the exact inverse of :class:`RGBDIntegrator` with the bundle's stale poses."""

    def __init__(self, weight: float = 1.0, color: bool = True) -> None:
        self.weight = weight
        self.color = color

    def deintegrate(self, reconstruction: Reconstruction, bundle: Bundle) -> None:
        vol = reconstruction.volume  # type: ignore[attr-defined]
        for frame, pose in zip(bundle.frames, bundle.poses):
            vol.deintegrate(_depth_of(frame, bundle), frame.intrinsics, pose, weight=self.weight,
                            color=frame.image if self.color else None)


def build(cfg: RGBDConfig | Mapping[str, Any]) -> MethodParts:
    """The rgbd parts from an :class:`RGBDConfig` (a mapping of its fields is checked into one)."""
    if not isinstance(cfg, RGBDConfig):
        cfg = node_from_config(RGBDConfig, cfg, "method", label="method=rgbd")
    voxel_size, trunc_voxels, max_depth = cfg.voxel_size, cfg.trunc_voxels, cfg.max_depth
    weight, block_size, color, carve = cfg.weight, cfg.block_size, cfg.color, cfg.carve_free_space

    def new_reconstruction() -> RGBDReconstruction:
        return RGBDReconstruction(TSDFVolume(voxel_size=voxel_size, trunc_voxels=trunc_voxels, max_depth=max_depth,
                                             block_size=block_size, color=color, carve_free_space=carve))

    return MethodParts(
        new_reconstruction=new_reconstruction,
        integrator=RGBDIntegrator(weight=weight, color=color),
        deintegrator=RGBDDeintegrator(weight=weight, color=color),
        info={"integration": "linear (TSDF)", "voxel_size": voxel_size, "trunc_voxels": trunc_voxels,
              "max_depth": max_depth, "color": color, "carve_free_space": carve},
    )
