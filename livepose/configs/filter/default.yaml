# Keyframes, bundles and the pose-update filter (the paper's settings). See docs/scheduler.md.
keyframe_translation_m: 0.1       # a frame is a keyframe once its camera moved this far from the previous keyframe ...
keyframe_rotation_deg: 15.0       # ... or turned this much
bundle_size: 9                    # keyframes per bundle; a full bundle is integrated (a `new` event)
update_threshold_m: 0.45          # update a bundle once the summed per-view camera-centre shift reaches this
rotation_weight_m_per_rad: 0.0    # metres charged per radian of rotation change (0 = centres only, as the paper)
max_updates_per_step: null        # cap on updates applied per time step, largest first; the rest wait (null = no cap)
