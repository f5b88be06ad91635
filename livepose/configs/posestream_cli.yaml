# `livepose posestream write [overrides] posestream.out=FILE` (alias: simulate): the pose stream
# of a dataset, written in the LivePose format (any posestream= works: simulated, static, livepose,
# trajectory, slam).
defaults:
  - _self_
  - dataset: synthetic          # dataset=hololens | dvmvs dataset.root=DIR | scannet | tum | sevenscenes | strayscanner | record3d | colmap
  - posestream: simulated       # posestream.preset=scannet_like | mild | severe, posestream.seed=N; static; trajectory posestream.file=F; slam
