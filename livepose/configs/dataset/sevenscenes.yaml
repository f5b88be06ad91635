# 7-Scenes sequence (tsdf-fusion layout): frame-XXXXXX.color.png|jpg, .depth.png (mm, 65535 = invalid),
# .pose.txt (4x4 camera-to-world), camera-intrinsics.txt (here or in the parent folder).
name: sevenscenes
root: ???                # e.g. /data/7scenes/chess/seq-01
scene: null
height: null             # null = the depth size
width: null
depth_scale: 1000.0
