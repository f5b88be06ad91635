# RGB-D fusion (BundleFusion-style): each keyframe's sensor depth is fused into the TSDF;
# de-integration is the exact inverse. Node passed to the method's build().
name: rgbd
voxel_size: 0.04      # metres
trunc_voxels: 3       # truncation distance in voxels (0.12 m at 4 cm)
max_depth: 3.0        # metres; farther depth is ignored
color: true           # average RGB per voxel (mesh vertex colours)
block_size: 8         # voxels per block edge of the sparse volume
weight: 1.0           # weight of each frame
carve_free_space: false  # true: also fuse the free space in front of the surface (+1), as KinectFusion does; docs/evaluation.md
