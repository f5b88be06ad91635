# A LivePose pose-stream file: one estimate per line, 14 numbers
# (issued frame, frame, 3x4 camera-to-world row-major); see docs/data.md.
name: livepose
file: ???        # relative paths are resolved against the current directory
