# ScanNet scene exported by SensReader: color/*.jpg (1296x968), depth/*.png (640x480 mm),
# pose/*.txt (4x4 camera-to-world, -inf = lost), intrinsic/intrinsic_{color,depth}.txt.
name: scannet
root: ???                # e.g. /data/scannet/scans/scene0000_00 (relative: from the current directory)
scene: null              # name in metrics.json (default: the folder name)
height: null             # common size of colour and depth; null = the depth size (640x480)
width: null
intrinsics_from: color   # color (scaled to the common size) | depth
depth_scale: 1000.0
livepose_file: null      # the scene's LivePose pose stream (default: <root>/livepose_poses.txt when present)
