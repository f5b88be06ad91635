# @package _global_
# Table 2 (e): DeepVideoMVS's pair network (no ConvLSTM state; the shipped pairnet weights) with de-integration.
defaults:
  - override /method: deepvideomvs
  - override /strategy: deintegrate
method:
  network: pair
