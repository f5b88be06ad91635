# @package _global_
# Table 2 (b): NeuralRecon reconstructed from scratch at every update (the same weights as (a)).
defaults:
  - override /method: neuralrecon
  - override /strategy: from_scratch
