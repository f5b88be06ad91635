# TUM RGB-D sequence: rgb.txt, depth.txt, groundtruth.txt (timestamps associated), depth PNG / 5000.
name: tum
root: ???                # e.g. /data/tum/rgbd_dataset_freiburg1_desk
scene: null
fx: 525.0                # intrinsics are not in the files: TUM's ROS default; freiburg1: 517.3 516.5 318.6 255.3
fy: 525.0
cx: 319.5
cy: 239.5
intrinsics_file: null     # a 3x3 K file (relative to root); default: <root>/K.txt when present, else fx/fy/cx/cy
height: null
width: null
depth_scale: 5000.0
max_dt: 0.02             # seconds between an rgb and its depth image
max_gt_gap: 0.1          # seconds between the ground-truth samples a pose is interpolated from
