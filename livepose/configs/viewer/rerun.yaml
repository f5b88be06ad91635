# viewer=rerun: a rerun recording / live view of the run (needs the `viewer` extra: rerun-sdk). docs/viewer.md
# Timelines: frame (the time step) and checkpoint. Nothing here changes the run's result (not in the fingerprint).
name: rerun
save: null            # FILE.rrd: write the recording (open it later with `rerun FILE.rrd`)
spawn: false          # true: open the native viewer and stream to it (needs a display)
serve: false          # true: serve a web viewer on web_port (no display needed)
web_port: 9090
grpc_port: 9876       # where spawn / serve stream the data
gt_mesh: true         # log the live ground-truth mesh (when it changed)
images: true          # log each keyframe's image, decimated to image_width
image_width: 128
normals: uncoloured   # vertex normals (shaded surfaces) for meshes without colours (the live GT) | all | none
trajectory_every: 10  # log the trajectory of current poses every N steps (and at every checkpoint)
camera_size: 0.08     # metres from a camera's centre to its drawn image plane
