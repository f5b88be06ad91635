# @package _global_
# Ablation: the pose-update filter's threshold (summed camera-centre shift that triggers an update,
# filter/default.yaml: 0.45 m, the paper's) for the online strategies of the chosen method.
#   livepose run -m experiment=ablation_threshold method=rgbd dataset=hololens
#   livepose report outputs/experiments/ablation_threshold/rgbd_dvmvs   (a row per strategy and threshold)
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      strategy: reintegrate,deintegrate
      filter.update_threshold_m: 0.15,0.3,0.45,0.6,0.9
  sweep:
    dir: outputs/experiments/ablation_threshold/${method.name}_${dataset.name}
    subdir: ${method.name}_${strategy.name}_thr${filter.update_threshold_m}_${livepose_scene:${dataset}}
