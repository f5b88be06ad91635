# @package _global_
# The paper's Table 2 (the ablation): NeuralRecon (a) learned de-integration, (b) from scratch,
# (c) from scratch with static-pose weights; DeepVideoMVS (d) fusion network with de-integration,
# (e) pair network with de-integration, (f) (d) re-computing depth before each re-integration.
# Each row is a file of configs/table2_row/ (a sweep over them).
#   livepose run -m experiment=table2 dataset=scannet dataset.root=/data/scannet/scans/scene0707_00
#   livepose report --table 2 outputs/experiments/table2/scannet
# The sweep folder is stable: a re-submitted sweep skips its finished runs (docs/running_the_benchmark.md).
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      +table2_row: a,b,c,d,e,f
  sweep:
    dir: outputs/experiments/table2/${dataset.name}
    subdir: ${hydra:runtime.choices.table2_row}_${method.name}_${strategy.name}_${livepose_scene:${dataset}}
