# @package _global_
# Sweep jobs as a SLURM job array (pip install livepose[cluster]: hydra-submitit-launcher).
#   livepose run -m experiment=table1 method=deepvideomvs dataset=scannet dataset.root=... \
#       cluster=slurm hydra.launcher.partition=cpu hydra.launcher.timeout_min=600
# Every key below is hydra.launcher.<key>=... on the command line; partition and account also come from
# the environment (LIVEPOSE_SLURM_PARTITION, LIVEPOSE_SLURM_ACCOUNT), set once per cluster.
# The array is named livepose_<method>_<dataset>; each task's run folder (and its log's first line)
# says method/strategy/scene. docs/running_the_benchmark.md.
defaults:
  - override /hydra/launcher: submitit_slurm
threads: 4                       # CPU threads per job: torch, numba, TSDF, OpenMP (= the cores SLURM gives it)
hydra:
  launcher:
    partition: ${oc.env:LIVEPOSE_SLURM_PARTITION,null}  # your cluster's partition (sinfo lists them); null = its default
    account: ${oc.env:LIVEPOSE_SLURM_ACCOUNT,null}
    timeout_min: 240             # per job: time one scene first (docs/running_the_benchmark.md, section 3)
    cpus_per_task: ${threads}
    mem_gb: 16
    gpus_per_node: 0             # 1 with device=cuda for the learned methods (their networks on the GPU; docs/performance.md)
    tasks_per_node: 1
    nodes: 1
    array_parallelism: 64        # tasks of the array running at once
    name: livepose_${method.name}_${dataset.name}
    submitit_folder: ${hydra.sweep.dir}/.submitit/%j
