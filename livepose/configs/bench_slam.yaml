# `livepose bench slam`: wall time per frame of the online SLAM (posestream=slam), reading
# the frames included, and the accuracy of its stream (ATE of the initial and the final
# estimates against the ground truth). Prints a table, then one JSON line; see docs/slam.md.
defaults:
  - dataset: hololens          # the real HoloLens sample of ../shared (373 frames, 540x360)
  - posestream: slam
  - _self_                     # last: the cache setting below wins over posestream/slam.yaml's

max_frames: null               # time only the first N frames (null: the whole sequence)
posestream:
  cache: false                 # a benchmark computes the stream, never replays it
