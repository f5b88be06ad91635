# @package _global_
# Table 2 (c): (b) with weights trained on static poses only (the paper used the original authors'
# weights; livepose ships its own static-pose model, docs/neuralrecon.md; method.weights=FILE for others).
defaults:
  - override /method: neuralrecon
  - override /strategy: from_scratch
method:
  weights: static
