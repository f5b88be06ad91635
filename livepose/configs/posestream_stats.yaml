# `livepose posestream stats FILE [overrides]`: the dataset is read only when an override
# names it (dataset=... or dataset.*=...): then its ground truth is the reference for the
# tracking error and gets a keyframe count of its own. The filter gives keyframes, bundles
# and bundle updates (filter.keyframe_translation_m=... etc.).
defaults:
  - _self_
  - dataset: synthetic          # dataset=hololens | dvmvs dataset.root=DIR | scannet | tum | sevenscenes | strayscanner | record3d | colmap
  - filter: default
