# A trajectory file as the pose stream: each frame's pose issued at its own frame, never updated.
# format: tum ("timestamp tx ty tz qx qy qz qw" per line, as ORB-SLAM / TUM tools write) | kitti (12 numbers per line,
# a row-major 3x4, one per frame). See docs/data.md.
name: trajectory
file: ???                # relative paths are resolved against the current directory
format: tum              # tum | kitti
match: auto              # auto (timestamps when the dataset has them, else line order) | timestamp | line
max_dt: 0.02             # seconds between a trajectory timestamp and the frame it is matched to
convention: c2w          # c2w | w2c: what the file's poses are
axes: opencv             # opencv | opengl: the file's camera axes
scale: 1.0               # multiply translations (e.g. 0.001 for millimetres)
