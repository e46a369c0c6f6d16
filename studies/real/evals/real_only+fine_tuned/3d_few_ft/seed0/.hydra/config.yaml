data:
  name: nuscenes
  root: /work/shared/data/nuscenes-0523
  version: v1.0-mini
  num_layers: 32
  cameras:
  - CAM_FRONT
  - CAM_FRONT_LEFT
  - CAM_FRONT_RIGHT
  - CAM_BACK
  - CAM_BACK_LEFT
  - CAM_BACK_RIGHT
  day_only: true
  min_lidar_points: 1
  classes:
  - Car
  - Pedestrian
  - Cyclist
  splits:
    train:
    - scene-0523:0-29
    val:
    - scene-0523:30-39
    test: null
  split_arg: scenes
  any_split: scenes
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
ckpt: /work/main/studies/real/runs/3d_few_ft/seed0/checkpoints/last.ckpt
results: null
results_layers: null
results_names: null
split: val
seed: 0
eval:
  layers:
  - 32
  - 16
  - 8
  - 4
  trim: layers
  topk: 40
  iou: 0.5
  interpolation: r40
  gt_region: square
  checkpoint: last
  per_camera: auto
  batch_size: 1
  num_workers: ${data.loader.num_workers}
  device: auto
  threads: auto
  precision: '32'
  channels_last: auto
  compile: false
  results_box: auto
  results_range:
    x:
    - 0.0
    - 50.0
    'y':
    - -25.0
    - 25.0
  kitti: true
