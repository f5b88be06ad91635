# The SLAM pose-stream simulator on the dataset's ground truth (see docs/data.md).
name: simulated
preset: scannet_like   # scannet_like (stats of the paper's ScanNet streams) | mild | severe
seed: ${oc.select:seed,0}  # the run's seed by default; the stream is a pure function of ground truth, preset and seed
fps: null              # frame rate for the preset's seconds; null = the dataset's (30 Hz if unknown)
params: {}             # per-field overrides of the preset, e.g. +posestream.params.lost_per_min=0
