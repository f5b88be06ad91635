# The built-in procedural rooms, rendered on the fly with exact depth and poses (the default).
name: synthetic
scene: 0          # room number: every number is a different room
seed: 0           # varies room, textures and camera path together
height: 240
width: 320
n_frames: 400     # 30 Hz: ~13 s of handheld video, a little more than one lap (a loop)
fps: 30.0
loops: 1.25       # laps round the room; > 1 revisits the start
hfov_deg: 65.0    # horizontal field of view
