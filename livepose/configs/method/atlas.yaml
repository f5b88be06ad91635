# Atlas (Murez et al. 2020): 2D features back-projected into a voxel grid as a running
# average (SUM and COUNT), a 3D CNN predicts the TSDF. Linear in the features, so a
# stale bundle is de-integrated exactly. Node passed to the method's build().
name: atlas
weights: default        # default = the shipped CPU-trained reduced model (livepose/plugins/atlas/weights/);
                        # or a path: a livepose final.pt, or the official Lightning final.ckpt
                        # (then set model: to the official sizes, see docs/atlas.md)
store: features         # features: keep each keyframe's feature map (fast F-) | images: recompute it
margin_blocks: 1        # re-predict the TSDF this many blocks (of block_size voxels) around a change
context_blocks: 1       # extra input blocks around the re-predicted region
block_size: 8           # voxels per block edge of the sparse feature volume (multiple of 8)
reprediction: local     # local: re-predict the TSDF around changed blocks | full: every block at each event (the original)
max_depth: null         # metres the rays are back-projected to; null = the network's max_depth (3 m)
volume_bounds: null     # [[x0, y0, z0], [x1, y1, z1]] metres: fill this fixed box with no depth cap (the original)
frac_bits: 16           # fixed-point bits of the stored feature sums (exact de-integration)
threads: 1              # torch intra-op threads
# Architecture; null = take it from the weights file. The official values are
# backbone_width 64, backbone_layers [3,4,6,3], fpn_channels 256, channels [32,64,128,256],
# layers_down [1,2,3,4], layers_up [3,2,1], voxel_size 0.04, image_size [640,480].
model: null
# Atlas's own training keys (`livepose train method=atlas`; common keys: configs/train.yaml).
# The shipped run is in docs/atlas.md.
train:
  gt_stride: 2           # every n-th loaded frame is fused into the ground-truth TSDFs
  frames_per_sample: 8   # frames back-projected per sample
  window: 60             # ... drawn from this many consecutive loaded frames
  crop: [40, 40, 32]     # sample crop in finest voxels (multiples of 8)
  val_samples: 4         # samples per validation scene
  balance: true          # loss: band and free space weighted equally (livepose deviation, see docs)
  mask_unseen: true      # loss: only voxels that got features from the sample's frames
  color_augmentation: false  # per-frame gain / bias / gamma jitter of the training images (not of validation)
  init: null             # start from these weights (a livepose final.pt)
