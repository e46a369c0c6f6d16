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
  cell: 0.125
  out_stride: 4
  max_group: null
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
  - _target_: ragno.data.augment.LabelCrop
    width: 256
    height: 256
    volume_power: 1.0
    max_shift: 0.5
    enabled: ${oc.select:label_crop,true}
  - _target_: ragno.data.augment.GlobalRotation
    max_angle: 22.5
    p: 1.0
  - _target_: ragno.data.augment.GlobalScaling
    low: 0.95
    high: 1.05
    p: 1.0
  - _target_: ragno.data.augment.HorizontalFlip
    p: 0.5
  - _target_: ragno.data.augment.ColorJitter
    brightness: 0.2
    contrast: 0.2
    saturation: 0.2
    hue: 0.02
    p: 1.0
backbone:
  name: none
  input_scale: 0.5
encoder:
  _target_: ragno.models.encoders.NDTEncoder
  name: ndt
  width: ${net.width}
  layers: ${net.layers}
  subcell: false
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
  gradient_clip_val: 10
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
  name: rpn
refine:
  name: none
  _target_: null
preset: 3D_few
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
  lr: 0.003
  weight_decay: 0.0
  one_cycle: true
  pct_start: 0.1
  schedule: null
  step_epochs: 15
  gamma: 0.8
targets:
  min_overlap: 0.1
  min_radius: 2
  ignore: true
loss:
  _target_: ragno.models.losses.RPNLoss
  cls_weight: 1.0
  reg_weight: 1.0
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
