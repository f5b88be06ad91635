# The real HoloLens sample of ../shared (373 frames, 540x360, DeepVideoMVS layout).
# LIVEPOSE_SHARED overrides where ../shared lies; relative roots are resolved against the current directory.
name: dvmvs
root: ${oc.env:LIVEPOSE_SHARED,../shared}/data/hololens-000
scene: hololens-000
height: null
width: null
depth_scale: 1000.0
poses:               # re-read poses.txt in another convention (null = camera-to-world, OpenCV axes, metres); docs/data.md
  convention: null   # c2w | w2c
  axes: null         # opencv | opengl
  scale: null        # multiply translations (e.g. 0.001 for millimetres)
