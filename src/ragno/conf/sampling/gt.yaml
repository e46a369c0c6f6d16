# Ground-truth sampling (copy-paste; SECOND / OpenPCDet's gt_sampling), for few real frames and LiDAR-only presets:
# objects of the training split, with their points, pasted into each training sample at another azimuth
# (ragno.data.gt_sampling). ragno train model=3d_all data=nuscenes ... sampling=gt
enabled: true
_target_: ragno.data.gt_sampling.GTSampling
counts: {Car: 6, Pedestrian: 4, Cyclist: 4}   # objects per class a sample holds after pasting (fill-up, not added)
min_points: 5      # bank: boxes of the training split with at least this many LiDAR points
margin: 0.5        # m added to the squares' sides in the collision test
p: 1.0             # share of samples that get objects pasted
