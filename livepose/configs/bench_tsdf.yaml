# `livepose bench tsdf`: our TSDF engine against Open3D's tensor VoxelBlockGrid on the
# same frames (integrate all, extract a mesh, de-integrate all). Prints a table, then JSON.
defaults:
  - _self_
  - dataset: dvmvs              # dataset.root=../shared/data/hololens-000

tsdf:
  voxel_size: 0.04              # metres; also try 0.02
  trunc_voxels: 3
  max_depth: 3.0
  block_size: 8
  color: true                   # both engines fuse RGB as well
  carve_free_space: false       # true: ours also fuses the free space in front of the surface (Open3D cannot)

max_frames: null                # null = every frame of the sequence
repeats: 3                      # interleaved passes; each frame counts with its fastest time
