# @package _global_
# Table 2 (a): NeuralRecon with the learned de-integration G- (the shipped live-pose weights).
defaults:
  - override /method: neuralrecon
  - override /strategy: deintegrate
