# `livepose run`: online reconstruction with pose updates, scored at every checkpoint.
# Every group below is overridable on the command line; `-m` sweeps comma lists.
defaults:
  - _self_
  - dataset: synthetic          # dataset=dvmvs dataset.root=../shared/data/hololens-000 | scannet | tum | sevenscenes | strayscanner | record3d | colmap
  - posestream: simulated       # posestream=static | livepose posestream.file=PATH | trajectory posestream.file=PATH
  - method: rgbd                # method=deepvideomvs | atlas | neuralrecon | <a plugin's method>
  - strategy: deintegrate       # strategy=no_updates | reintegrate | from_scratch
  - filter: default             # filter.update_threshold_m=0.45 filter.bundle_size=9 ...
  - eval: default               # eval.stride=4 (fast, approximate) eval.trim=false ...
  - viewer: none                # viewer=rerun viewer.save=run.rrd | viewer.spawn=true | viewer.serve=true (docs/viewer.md)
  - optional experiment: null   # experiment=table1 | table2 | ablation_threshold | ... (configs/experiment/, a sweep each)
  - optional cluster: null      # cluster=local (joblib, all cores) | slurm (submitit): pip install livepose[cluster]
  - optional local: default     # git-ignored machine settings (configs/local/default.yaml); missing is fine
  - override hydra/job_logging: livepose   # hydra overrides must close the list

seed: 0
max_frames: null                # stop after this many frames (quick looks); null = whole sequence
device: cpu                     # cpu | cuda | cuda:N: the networks of a method that can (MethodSpec.devices); TSDF + eval stay on the CPU
save_meshes: true               # mesh_final.ply and gt_final.ply in the run directory | checkpoints: also a
                                # numbered pair per checkpoint in checkpoint_meshes/ | false
resume: null                    # path of a session checkpoint (or its run folder) to resume from
checkpoint_every: 0             # save a session checkpoint every N time steps (0 = never)
overwrite: false                # a folder that already holds a run: true replaces it (atomically, when the new one is
                                # done); false skips a finished run of the same config (fingerprint) and refuses others
align_gravity: auto             # true: rotate the scene (GT and every pose estimate) so its "up" is +z | false | auto:
                                # only for z-up methods (atlas: trained on z-up rooms, MethodSpec.z_up) and scenes whose up
                                # is > 10 deg off +z (the hololens sample is y-up). docs/data.md
warmup: true                    # integrate one frame into a throwaway scene first, so JIT/first-call costs stay out of latencies
threads: null                   # CPU threads of the run: torch, numba, the TSDF engine, OpenMP/BLAS (null = leave as is);
                                # set it when jobs run side by side (cluster=local | slurm set it), docs/running_the_benchmark.md

hydra:
  run:
    dir: outputs/runs/${now:%Y-%m-%d_%H-%M-%S}_${method.name}_${strategy.name}
  sweep:
    dir: outputs/multiruns/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${method.name}_${strategy.name}
  job:
    chdir: false
  callbacks:
    sweep_failures:             # after a sweep: exit status 1 naming the job folders that failed (any launcher)
      _target_: livepose.core.commands.run.SweepFailures
