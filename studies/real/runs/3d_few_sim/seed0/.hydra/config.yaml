data:
  name: synthetic_nuscenes
  root: /work/main/studies/real/data/synthetic
  frames: 50
  frames_per_scene: 10
  val_fraction: 0.2
  sensor: hdl32
  seed: 0
  sim:
    surround_width: null
    surround_height: null
    num_labelled:
    - 14
    - 30
    num_distractors: null
    class_weights:
    - 0.82
    - 0.15
    - 0.03
    min_distance: null
    max_distance: 60.0
    front_fraction: null
    elevations_deg: null
    azimuth_res_deg: null
    range_noise: null
    dropout: null
    max_slope: null
    roughness: null
    object_sizes: nuscenes
    object_return:
    - 0.15
    - 40.0
    intensity_scale: 0.25
    image_brightness: 1.5
    image_saturation: 0.55
    open_fraction: null
  workers: 0
  num_layers: 32
  cameras:
  - CAM_FRONT
  - CAM_FRONT_LEFT
  - CAM_FRONT_RIGHT
  - CAM_BACK
  - CAM_BACK_LEFT
  - CAM_BACK_RIGHT
  classes:
  - Car
  - Pedestrian
  - Cyclist
  min_lidar_points: 1
  splits:
    train: train
    val: val
    test: val
  split_arg: split
  reader:
    _target_: ragno.data.synthetic.nuscenes_reader.SyntheticNuScenes
    _partial_: true
    root: ${..root}
    frames: ${..frames}
    frames_per_scene: ${..frames_per_scene}
    val_fraction: ${..val_fraction}
    sensor: ${..sensor}
    seed: ${..seed}
    sim: ${..sim}
    workers: ${..workers}
    cameras: ${..cameras}
    classes: ${..classes}
    min_lidar_points: ${..min_lidar_points}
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
  enabled: false
augment:
  _target_: ragno.data.augment.Augment
  stages:
  - _target_: ragno.data.augment.LabelCrop
    width: 256
    height: 256
    volume_power: 1.0
    max_shift: 0.5
    enabled: ${oc.select:label_crop,true}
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
  max_epochs: 8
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
