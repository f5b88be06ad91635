# `livepose train method=<name> [overrides]`: train a learned method with the shared harness
# (livepose/core/training, docs/training.md): the core runs the method's TrainRecipe. The method's own
# training keys live in its typed config (method.train.*); the keys below are common to every learned method.
defaults:
  - _self_
  - method: ???                 # method=deepvideomvs | atlas | neuralrecon
  - override hydra/job_logging: livepose

seed: 0                         # seeds torch, numpy and random before the network is built
device: cpu                     # cpu | cuda | cuda:N: where the network trains (data loading stays on the CPU)
out_dir: null                   # run folder (checkpoint.pt, final.pt, history.jsonl); null = the hydra run dir
resume: true                    # continue from out_dir/checkpoint.pt when it exists
export: null                    # also copy final.pt here (e.g. the plugin's weights/ folder)

optim:                          # livepose.core.training.FitConfig
  steps: 200
  lr: 1.0e-4                    # peak learning rate
  lr_schedule: constant         # constant | cosine (decay to lr * min_lr_ratio at `steps`)
  warmup_steps: 0               # linear warm-up steps
  min_lr_ratio: 0.05
  weight_decay: 0.0
  grad_clip: 5.0
  log_every: 10
  validate_every: 0             # 0 = validate once, at the end
  checkpoint_every: 50
  max_minutes: 0                # stop (after a checkpoint) when this much wall time is used; 0 = no limit
  threads: 1                    # torch threads; the shared machines have 2 cores
  progress: true
  amp: "off"                    # mixed precision: off | bf16 | fp16 (autocast on the device; fp16 on CUDA with a gradient scaler)
  bn_recalibration_batches: null  # after the last step, re-estimate BatchNorm statistics over this many training
                                # batches; null = the method's recipe default (neuralrecon 24, the others 0)

data:
  stride: 1                     # use every stride-th frame of each scene
  cache_mb: null                # decoded training frames kept in memory over all scenes (least recently used out); null = all
  train_split: null             # {file: scannetv2_train.txt, root: /data/scannet/scans, dataset: {name: scannet}}: every
                                # scene of a split file, added to train_scenes (docs/training_at_scale.md)
  val_split: null               # the same for val_scenes
  max_frames: null              # at most this many frames per training scene
  val_max_frames: 60            # at most this many frames per validation scene
  train_scenes:                 # dataset config nodes, opened through the dataset registry
    - {name: synthetic, seed: 11}
    - {name: synthetic, seed: 12}
    - {name: synthetic, seed: 13}
    - {name: synthetic, seed: 14}
  val_scenes:                   # held out: other seeds, and the real hololens sample
    - {name: synthetic, seed: 101}
    - {name: synthetic, seed: 102}
    - {name: dvmvs, root: "${oc.env:LIVEPOSE_SHARED,../shared}/data/hololens-000", scene: hololens-000, depth_scale: 1000.0}

hydra:
  run:
    dir: outputs/train/${now:%Y-%m-%d_%H-%M-%S}_${method.name}
  job:
    chdir: false
