# `livepose bench render`: time per frame of the synthetic renderer (Open3D RaycastingScene
# + shading) along the default camera path, at each image size. Prints a table, then JSON.
defaults:
  - _self_
  - dataset: synthetic

sizes: [[240, 320], [480, 640]]   # (height, width) pairs
frames: 60                        # frames timed per size, spread over the sequence
warmup: 3                         # untimed renders first (numba cache load, Open3D's BVH)
