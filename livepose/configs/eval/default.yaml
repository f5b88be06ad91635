# The online evaluation (docs/evaluation.md): at every checkpoint, the live ground truth
# (paper Eq. 1: GT depth of the frames up to t fused with their CURRENT poses), trimming,
# and the NeuralRecon mesh metrics.
enabled: true          # false: no evaluation (metrics.json then has no acc..fscore)
# live ground truth: TSDF fusion of the GT depth (the paper's 4 cm)
voxel_size: 0.04       # metres
trunc_voxels: 3        # truncation distance in voxels (12 cm)
max_depth: 3.0         # metres; deeper GT depth is ignored
# Frames used by the live GT and by trimming: 0, stride, 2*stride, ... <= t, and t itself.
# 1 (the default) is the paper's Eq. 1: every frame up to t. A larger stride is a fast,
# approximate option (metrics.json and the report's caption record it): on the
# fast-moving hololens sample stride 4 keeps 87% of the every-frame GT's surface (8: 72%)
# and moves the rgbd F-score by about as much as the gaps between strategies.
# docs/performance.md, "Evaluation", has the costs.
stride: 1
# trimming: render the predicted mesh into those cameras and re-fuse the depths, so
# geometry no camera saw is not scored
trim: true
trim_scale: 0.25       # render resolution relative to the frames (0.25 of 540x360 = 135x90)
# metrics
threshold: 0.05        # metres: precision / recall distance
downsample: 0.02       # metres: voxel downsampling of both vertex sets (0 = none)
workers: 1             # threads of the evaluation: KD-tree queries, the GT / trim TSDF updates and the trim ray casting
                       # (-1: all cores for the queries and the ray casting, the run's `threads` for the TSDF)
depth_cache_mb: 512    # GT depths kept in memory for re-integration
