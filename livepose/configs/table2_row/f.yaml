# @package _global_
# Table 2 (f): (d) with the depth re-computed by the network before each re-integration.
defaults:
  - override /method: deepvideomvs
  - override /strategy: deintegrate
method:
  recompute_depth_on_update: true
