"""The rgbd method's options: the one source of its defaults (``method=rgbd method.<field>=...``).

livepose stores this dataclass in Hydra's ConfigStore as ``method/rgbd`` (there is no
yaml): a misspelt field or a wrong type fails while the config is composed, a value out
of range before the method is built, each naming the key.
"""

from __future__ import annotations

from dataclasses import dataclass

from livepose.core.validation import setting


@dataclass
class RGBDConfig:
    """RGB-D fusion (BundleFusion-style): each keyframe's sensor depth fused into the TSDF; F- is its exact inverse."""

    voxel_size: float = setting(0.04, "metres: TSDF voxel edge", gt=0)
    trunc_voxels: float = setting(3.0, "truncation distance in voxels (0.12 m at 4 cm)", gt=0)
    max_depth: float = setting(3.0, "metres; farther depth is ignored", gt=0)
    color: bool = setting(True, "average RGB per voxel (mesh vertex colours)")
    block_size: int = setting(8, "voxels per block edge of the sparse volume", ge=2, le=32)
    weight: float = setting(1.0, "weight of each frame", gt=0)
    carve_free_space: bool = setting(False, "also fuse the free space in front of the surface (+1) over the blocks the "
                                            "frustum passes, as KinectFusion does; exact de-integration kept (docs/evaluation.md)")
