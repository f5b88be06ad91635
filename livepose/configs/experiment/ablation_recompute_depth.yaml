# @package _global_
# Ablation (Table 2 rows d and f): DeepVideoMVS with de-integration, with and without the depth
# re-computed by the network (new poses, new measurement frames) before each re-integration.
#   livepose run -m experiment=ablation_recompute_depth dataset=hololens
defaults:
  - override /method: deepvideomvs
  - override /strategy: deintegrate
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      method.recompute_depth_on_update: false,true
  sweep:
    dir: outputs/experiments/ablation_recompute_depth/${method.name}_${dataset.name}
    subdir: ${method.name}_${strategy.name}_recompute${method.recompute_depth_on_update}_${livepose_scene:${dataset}}
