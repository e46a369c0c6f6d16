# nuScenes (v1.0-mini / v1.0-trainval layout): ROOT/<version>/*.json, ROOT/samples/{LIDAR_TOP,CAM_*}.
# One sample per (keyframe, camera), in a frame whose x axis is the camera's viewing direction.
name: nuscenes
root: ???              # data.root=/path/to/nuscenes (required)
version: v1.0-mini
num_layers: 32         # HDL-32E
cameras: [CAM_FRONT, CAM_FRONT_LEFT, CAM_FRONT_RIGHT, CAM_BACK, CAM_BACK_LEFT, CAM_BACK_RIGHT]
day_only: true         # scenes whose description mentions "night" are left out
min_lidar_points: 1    # annotations with fewer LiDAR points (the table's num_lidar_pts) are dropped, and counted:
                       # nothing can propose them from this sweep. nuScenes' own detection evaluation and OpenPCDet's
                       # nuScenes training drop the boxes without points too; 0 keeps every box (in scene-0523, 33 % of
                       # the cars in the search space hold no point of the keyframe sweep: docs/results/real.md)
classes: [Car, Pedestrian, Cyclist]
# What each split holds; null = every (day) scene of the version. An entry is a scene name, a range of a
# scene's keyframes (0-based, inclusive, in time order) or a sample token (ragno.data.nuscenes.KeyframeSelection):
#   data.splits.train=[scene-0523:0-29] data.splits.val=[scene-0523:30-39]     (two splits inside one scene)
#   split=scene-0523:30-39 (eval, predict, diagnose: any such entries, comma-separated, as the split itself)
splits: {train: null, val: null, test: null}
split_arg: scenes
any_split: scenes     # split= may also be entries as above (scene-..., NAME:A-B, sample tokens)
reader:
  _target_: ragno.data.nuscenes.NuScenesReader
  _partial_: true
  root: ${..root}
  version: ${..version}
  cameras: ${..cameras}
  day_only: ${..day_only}
  min_lidar_points: ${..min_lidar_points}
  classes: ${..classes}
loader:
  batch_size: 4
  val_batch_size: 1
  num_workers: 2
  pin_memory: true
  persistent_workers: false
