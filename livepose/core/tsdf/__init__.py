"""The TSDF engine: sparse voxel blocks, exact de-integration, marching-cubes meshes.

A leaf of livepose: it imports nothing of the methods, the scheduler or the plugins.
"""

from livepose.core.tsdf.volume import TSDFVolume, set_num_threads

__all__ = ["TSDFVolume", "set_num_threads"]
