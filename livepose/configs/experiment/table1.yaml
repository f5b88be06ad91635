# @package _global_
# The paper's Table 1 block for one method: its four online strategies on the chosen scenes.
#   livepose run -m experiment=table1 method=deepvideomvs dataset=scannet dataset.root=/data/scannet/scans/scene0707_00
#   livepose report outputs/experiments/table1/deepvideomvs_scannet
# Scenes are one more sweep dimension (-m dataset.root=A,B or dataset.scene=..., docs/running_the_benchmark.md).
# The sweep folder below is stable (no timestamp), so re-submitting the same command finds the finished
# runs and skips them (same config fingerprint); only what is missing runs. Another setting for the same
# method and dataset is refused there: give it its own folder (hydra.sweep.dir=...).
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      strategy: no_updates,reintegrate,deintegrate,from_scratch
  sweep:
    dir: outputs/experiments/table1/${method.name}_${dataset.name}
    subdir: ${method.name}_${strategy.name}_${livepose_scene:${dataset}}
