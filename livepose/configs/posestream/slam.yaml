# An online RGB-D SLAM (BundleFusion's structure, on a CPU): the stream is computed as the
# frames arrive, inside `livepose run`; see docs/slam.md. Needs depth and OpenCV
# (pip install 'livepose[slam]'). Ground truth is read only for the anchor.
name: slam
anchor: gt_first_frame     # gt_first_frame: frame 0 gets its ground-truth pose (metrics compare) | identity
cache: true                # store the computed stream; a run with the same data + settings replays it
cache_dir: ~/.cache/livepose/slam   # relative paths: from the current directory
# features and the robust rigid fit
n_features: 1000           # ORB keypoints per frame (only where depth is near)
max_width: 640             # wider frames are downscaled for tracking
depth_min_m: 0.1
depth_max_m: 6.0
ransac_threshold_m: 0.04   # inlier distance of a 3D correspondence
ransac_iterations: 128
min_inliers: 20            # fewer inliers: the fit fails (the frame may be lost)
# dense RGB-D odometry (Open3D, hybrid photometric + geometric) refining each frame-to-frame fit
dense: true
dense_width: 160           # image width it runs at
dense_max_correction_m: 0.05   # a dense result further than this from the sparse fit is rejected
dense_max_correction_deg: 3.0
# chunks and keyframes
chunk_size: 11             # frames per chunk; consecutive chunks share one frame (the next keyframe)
local_pairs: 2             # also fit every 2nd chunk frame (and the last) to the chunk's keyframe; 1: all, 0: none
recent_keyframes: 2        # loop-closure candidates: the recent keyframes ...
nearby_keyframes: 3        # ... the nearest ones by the current estimate ...
nearby_radius_m: 2.0
nearby_angle_deg: 60.0
similar_keyframes: 3       # ... and the visually most similar (small blurry image correlation)
similar_min: 0.3
loop_min_inliers: 30       # geometric verification of a keyframe match
loop_prune_m: 0.1          # loop edges still disagreeing by more than this after a solve are pruned
# issuing
reissue_m: 0.01            # re-issue a frame when its pose moved by more than this ...
reissue_deg: 0.5           # ... or turned by more than this since it was last issued
# lost tracking
recover_lost: 30           # lost frames re-registered when tracking resumes
reinit_after: 30           # lost this many frames in a row: a new map segment starts (0 = stay lost)
seed: 0                    # RANSAC samples (the stream is deterministic for one seed)
