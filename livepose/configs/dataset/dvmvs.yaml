# DeepVideoMVS scene folder: K.txt, poses.txt (one row-major 4x4 per line), images/*.png, depth/*.png (uint16 mm).
name: dvmvs
root: ???            # the scene folder; relative paths are resolved against the current directory
scene: null          # name written to metrics.json (default: the folder name)
height: null         # resize every frame to height x width (intrinsics scaled); null = native size
width: null
depth_scale: 1000.0  # depth PNG units per metre
poses:               # re-read poses.txt in another convention (null = camera-to-world, OpenCV axes, metres); docs/data.md
  convention: null   # c2w | w2c
  axes: null         # opencv | opengl
  scale: null        # multiply translations (e.g. 0.001 for millimetres)
