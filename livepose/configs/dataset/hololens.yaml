# The real HoloLens sample of ../shared (373 frames, 540x360, DeepVideoMVS layout).
# LIVEPOSE_SHARED overrides where ../shared lies; relative roots are resolved against the current directory.
name: dvmvs
root: ${oc.env:LIVEPOSE_SHARED,../shared}/data/hololens-000
scene: hololens-000
height: null
width: null
depth_scale: 1000.0
