# @package _global_
# Table 2 (d): DeepVideoMVS (fusion network) with de-integration.
defaults:
  - override /method: deepvideomvs
  - override /strategy: deintegrate
