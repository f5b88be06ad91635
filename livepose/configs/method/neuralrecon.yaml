# NeuralRecon (Sun et al. 2021) with the learned de-integration GRU G- (livepose paper, Sec. 4.4).
# Node passed to the method's build(); `livepose train method=neuralrecon` reads train.*.
name: neuralrecon
weights: default      # a livepose weights file (final.pt of livepose train); default = the shipped small CPU model;
                      # static = the shipped model trained on static poses only (Table 2 row c)
untrained: false      # true: random weights (tests only)
threads: null         # torch threads at inference; null = leave as is
exact_site_removal: false  # true: record the sites each bundle's pass produced; a de-integration then deletes the
                           # sites no remaining bundle produced (exact) and G- rewrites the shared ones; false: G- alone
                           # (the paper). Measured in docs/neuralrecon.md; training episodes follow the same setting.
empty_fragment: keep  # a G+ pass where no voxel survives an occupancy test: keep the TSDF map as it was (the
                      # original) | clear: wipe it inside the fragment volume (livepose before; docs/neuralrecon.md)
model:               # inference overrides of the network config stored with the weights (null = as trained);
                     # other NeuralReconConfig fields can be added with +method.model.<field>=...
  z_placement: null  # floor (z up, floor at z = 0: ScanNet, synthetic) | centre (unknown gravity, e.g. hololens)
  n_vox: null        # fragment volume side in voxels (multiple of 8)
train:
  posestream: {name: simulated, preset: scannet_like, seed: 0}   # the dynamic poses the trace is recorded with
  filter: null        # scheduler filter settings for the trace (null = filter/default: 9 keyframes, 0.45 m)
  update_fraction: 0.7  # share of episodes that de-integrate and re-integrate a bundle
  chain_calls: 0        # 0: an update episode is context bundle + target + G- + G+; N > 0: replay the N trace calls
                        # before the update (no loss, earlier updates included), supervise G- and G+ only
  init: null          # start from these weights (a final.pt)
  model:              # the network trained on the CPU (NeuralReconConfig); the original is 640x480, 96^3 at 4 cm, width 1
    image_height: 96
    image_width: 128
    n_vox: 32
    voxel_size: 0.08
    alpha: 0.5
    width: 0.5
    max_depth: 3.0
    z_placement: floor
    floor_z: -0.2
    train_num_sample: [256, 1024, 4096]
