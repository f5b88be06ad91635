# Stray Scanner capture (iPhone/iPad LiDAR): rgb.mp4, depth/NNNNNN.png (uint16 mm), confidence/ (0-2),
# camera_matrix.csv (3x3 for the RGB size), odometry.csv (camera-to-world, OpenCV camera axes, ARKit's y-up world).
# Needs the capture extra (PyAV): pip install 'livepose[capture]'. See docs/data.md.
name: strayscanner
root: ???                # the capture folder (the app names it after a hash); relative: from the current directory
scene: null              # name in metrics.json (default: the folder name)
resolution: depth        # depth: frames at the depth map's size (RGB resized, its intrinsics scaled) | rgb: RGB size (depth upsampled nearest-neighbour)
height: null             # an explicit frame size overrides resolution (both or neither)
width: null
min_confidence: 1        # depth with ARKit confidence below this is dropped: 0 keeps all, 1 drops low, 2 keeps high only
depth_scale: 1000.0      # depth PNG units per metre (the app writes millimetres)
video_cache_frames: 4    # decoded frames kept in memory (the video is decoded lazily, frame by frame)
poses:                   # re-read the poses in another convention (null = the format's own); docs/data.md
  convention: null       # c2w | w2c
  axes: null             # opencv | opengl
  scale: null            # multiply translations (e.g. 0.001 for millimetres)
