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
voxel:
  _target_: ragno.data.voxelize.Voxelizer
  x_range:
  - 0.0
  - 50.0
  y_range:
  - -25.0
  - 25.0
  cell: 0.25
  out_stride: 2
  max_group: 32
trim:
  _target_: ragno.data.trim.LayerTrim
  min_fraction: 0.2
  max_fraction: 0.4
sampling:
  enabled: true
  _target_: ragno.data.gt_sampling.GTSampling
  counts:
    Car: 6
    Pedestrian: 4
    Cyclist: 4
  min_points: 5
  margin: 0.5
  p: 1.0
augment:
  _target_: ragno.data.augment.Augment
  stages:
  - _target_: ragno.data.augment.HorizontalFlip
    p: 0.5
backbone:
  name: none
  input_scale: 0.5
encoder:
  _target_: ragno.models.pfn.PFNEncoder
  name: pfn
  width: ${net.width}
  max_pillars:
  - 16000
  - 40000
  z_offset: -1.0
fusion:
  _target_: ragno.models.fusion.NoFusion
  name: none
  modality: ${net.modality}
  width: ${net.width}
  layers: ${net.layers}
  base_stride: ${net.base_stride}
merge:
  name: softmax
  op: softmax
trainer:
  accelerator: auto
  strategy: auto
  devices: 1
  num_nodes: 1
  precision: 32-true
  max_epochs: 24
  min_epochs: null
  max_steps: -1
  max_time: null
  limit_train_batches: null
  limit_val_batches: null
  limit_test_batches: null
  val_check_interval: null
  check_val_every_n_epoch: 4
  num_sanity_val_steps: null
  log_every_n_steps: 10
  accumulate_grad_batches: 1
  gradient_clip_val: null
  gradient_clip_algorithm: null
  deterministic: null
  benchmark: null
  fast_dev_run: false
  overfit_batches: 0.0
  sync_batchnorm: false
  enable_progress_bar: false
  enable_model_summary: null
  reload_dataloaders_every_n_epochs: 0
  detect_anomaly: false
  profiler: null
arch:
  _target_: ragno.models.pointpillars.PointPillars
  name: pointpillars
  width: ${net.width}
  layer_nums:
  - 3
  - 5
  - 5
  layer_strides:
  - 2
  - 2
  - 2
  upsample_strides:
  - 1
  - 2
  - 4
  anchors:
    Car:
      size:
      - 1.6
      - 3.9
      matched: 0.6
      unmatched: 0.45
    Pedestrian:
      size:
      - 0.6
      - 0.8
      matched: 0.5
      unmatched: 0.35
    Cyclist:
      size:
      - 0.6
      - 1.76
      matched: 0.5
      unmatched: 0.35
  pre_nms: 1000
  nms_iou: 0.5
  min_score: 0.0
  bn_momentum: 0.1
refine:
  name: none
  _target_: null
preset: PP_few
net:
  width: 16
  layers: 2
  modality: lidar
  prior: 0.1
  init: default
  base_stride: 4
  reg_merge: same
  size: log
optim:
  lr: 0.002
  weight_decay: 0.0001
  one_cycle: true
  pct_start: 0.1
  schedule: step
  step_epochs: 1
  gamma: 0.8
targets:
  min_overlap: 0.1
  min_radius: 2
  ignore: true
loss:
  _target_: ragno.models.pointpillars.AnchorLoss
  cls_weight: 1.0
  reg_weight: 2.0
  alpha: 0.25
  gamma: 2.0
  smooth_l1_beta: 0.1111111111111111
label_crop: false
top_k: 20
seed: 0
objective: val/mAP
init: null
freeze: []
ckpt_path: last
checkpoint_every_n_steps: null
threads: auto
channels_last: auto
ema: null
compile: false
