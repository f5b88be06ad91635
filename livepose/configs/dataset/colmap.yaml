# COLMAP reconstruction: sparse/0/{cameras,images}.txt (or .bin) and images/. World-to-camera poses are converted to
# camera-to-world; cx, cy shifted by -0.5 (COLMAP's pixel centres are at +0.5). No depth: monocular methods only, and
# no ground truth to score (eval.enabled=false). See docs/data.md.
name: colmap
root: ???                # the COLMAP project folder
scene: null
model: null              # the model folder (relative to root); null: the first of sparse/0, sparse, root with a model
model_format: auto       # auto (text if cameras.txt is there, else binary) | text | binary
images: images           # the image folder (relative to root)
scale: 1.0               # SfM has no metric scale: translations are multiplied by this (metres per model unit)
undistort: true          # SIMPLE_RADIAL / RADIAL / OPENCV / FULL_OPENCV images are undistorted on read; false refuses them
height: null             # resize every frame (intrinsics scaled); null = the cameras' size
width: null
poses:
  convention: null       # c2w | w2c (null: COLMAP's w2c)
  axes: null
  scale: null
