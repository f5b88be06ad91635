# Record3D capture (iPhone/iPad LiDAR): the .r3d export (a zip) or the folder it unzips to:
# metadata (JSON: w, h, K column-major, poses qx qy qz qw tx ty tz in ARKit/OpenGL camera axes), rgbd/N.jpg,
# rgbd/N.depth (LZFSE float32 m), rgbd/N.conf. Needs the capture extra (lzfse): pip install 'livepose[capture]'.
name: record3d
root: ???                # the .r3d file, or the folder it was unzipped into
scene: null              # name in metrics.json (default: the file / folder name)
resolution: depth        # depth | rgb (as for strayscanner)
height: null
width: null
min_confidence: 1        # 0 | 1 | 2 (when rgbd/N.conf files are present)
poses:
  convention: null       # c2w | w2c (null: Record3D's c2w)
  axes: null             # opencv | opengl (null: Record3D's opengl)
  scale: null
