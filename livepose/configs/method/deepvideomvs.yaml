# DeepVideoMVS (FusionNet): learned multi-view depth per keyframe, fused into the TSDF;
# de-integration is exact (stored depths fused again at the stale poses with negative weight).
name: deepvideomvs
weights: null                   # livepose checkpoint (final.pt of `livepose train`); null = the shipped default
weights_dir: null               # folder with the five official files 0_feature_extractor ... 4_decoder (wins over weights)
model: {}                       # widths for weights_dir; {} = the official architecture
image_size: null                # [height, width] network input, multiples of 32; null = the checkpoint's ([256, 320] official)
n_measurement_frames: 2         # measurement frames per keyframe (the sample predictions used 3)
buffer_size: 30                 # keyframe buffer
keyframe_pose_distance: 0.1     # combined pose distance that makes a keyframe for the network
optimal_t: 0.15                 # ideal measurement baseline, metres
optimal_r: 0.0
lost_limit: 30                  # invalid poses in a row that count as lost tracking (buffer + LSTM reset)
depth_filter_rel: 0.0           # > 0: drop pixels no recent depth agrees with within this relative error (our addition; 0 = off)
depth_filter_views: 2           # how many previous predicted depths the filter compares with
measurement_poses: arrival      # arrival: a buffered keyframe measures with the pose it came with (the original; every
                                # strategy alike) | latest: with the latest pose the method got (no_updates: never new)
recompute_depth_on_update: false  # true: re-run the network with the new poses before re-integration
voxel_size: 0.04                # TSDF, metres
trunc_voxels: 3
max_depth: 3.0                  # depth beyond this is not fused
color: true
carve_free_space: true          # also fuse the free space in front of the surface (+1), as the original's dense fusion does
                                # (docs/deepvideomvs.md: better on both scenes; false = the truncation band only)
weight: 1.0
threads: null                   # torch threads for inference (null = leave as is)

train:                          # `livepose train method=deepvideomvs` (docs/deepvideomvs.md)
  model: {mnasnet_alpha: 0.35, fpn_channels: 16, hyper_channels: 6, n_planes: 64, min_depth: 0.25, max_depth: 20.0}
  image_size: [128, 160]        # [height, width]
  batch_size: 2
  sequence_length: 4            # keyframes per sample; the first only serves as a measurement frame
  n_measurement_frames: 2
  keyframe_pose_distance: 0.1
  scale_augmentation: [0.666, 1.5]  # depth and translation scaled together (geometry stays exact)
  color_augmentation: true
  detach_measurement_features: true  # no gradient through the measurement warp (about 2x cheaper backward)
  cost_volume_loss: 0.0         # weight of the cross-entropy on the raw cost volume (our addition; 0 = the original's loss)
  init: null                    # start from this livepose checkpoint
