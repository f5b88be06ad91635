# @package _global_
# Ablation: keyframes per bundle (filter/default.yaml: 9, the paper's) for the online strategies.
#   livepose run -m experiment=ablation_bundle_size method=rgbd dataset=hololens
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      strategy: no_updates,reintegrate,deintegrate
      filter.bundle_size: 3,6,9,12,18
  sweep:
    dir: outputs/experiments/ablation_bundle_size/${method.name}_${dataset.name}
    subdir: ${method.name}_${strategy.name}_bundle${filter.bundle_size}_${livepose_scene:${dataset}}
