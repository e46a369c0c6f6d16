# Simulated nuScenes (ragno.data.synthetic.nuscenes_reader): the HDL-32E and six surround cameras written
# in the nuScenes layout into ROOT/<fingerprint of the generator config> on first use, and read by the
# nuScenes reader, the same code path as data=nuscenes: each keyframe x camera is its own sample in the
# camera's frame. The pretraining set of a model that is fine-tuned on real nuScenes with init=:
#   ragno train model=3d_few data=synthetic_nuscenes                   (pretrain, scale=cpu)
#   ragno train model=3d_few data=nuscenes data.root=... init=RUN_DIR  (fine-tune on the real scene)
name: synthetic_nuscenes
root: ${oc.env:RAGNO_CACHE,'~/.cache/ragno'}/synthetic   # cache folder (RAGNO_CACHE or ~/.cache/ragno)
frames: 50             # keyframes (train + val), 6 samples each: 240 train samples, as the real scene's 40 keyframes
frames_per_scene: 10
val_fraction: 0.2      # the last scenes are val
sensor: hdl32          # 32 lasers, as LIDAR_TOP
seed: 0
# Simulator options (ragno.data.synthetic.SimConfig), as data=synthetic's; null = the simulator's default. The
# values set here match the real scene-0523 (docs/results/sim2real.md, "after"); each set back to null gives the
# KITTI-like simulator ("before"):
sim:
  surround_width: null     # each of the six cameras (1600 x 900)
  surround_height: null
  num_labelled: [14, 30]   # real: 18.9 cars per keyframe, 4.1 class boxes per camera sample (sim before: 6-16, 2.0)
  num_distractors: null
  class_weights: [0.82, 0.15, 0.03]  # Car, Pedestrian, Cyclist: real 550 cars, 81 pedestrians, no labelled cyclist
  min_distance: null
  max_distance: 60.0       # real cars reach past the 50 m search space (median range 45.6 m); they occlude
  front_fraction: null
  elevations_deg: null
  azimuth_res_deg: null
  range_noise: null
  dropout: null
  max_slope: null
  roughness: null
  object_sizes: nuscenes   # real cars 4.61 x 2.03 x 1.70 m against KITTI's 3.88 x 1.63 x 1.53
  object_return: [0.15, 40.0]  # real cars: median 9.5 points at 20-30 m, 53 % empty at 40-50 m (sim before: 25, 11 %)
  intensity_scale: 0.25    # real median intensity 0.03 (ground), 0.01 (objects): ~0.2x the simulator's
  image_brightness: 1.5    # real mean RGB 0.43 against the simulator's 0.28
  image_saturation: 0.55   # real HSV saturation 0.13 against 0.24
  open_fraction: null      # chance that a building block is left out (open ground); null = 0, closed street canyons
workers: 0             # generation processes, 0 = one per CPU core
num_layers: 32
cameras: [CAM_FRONT, CAM_FRONT_LEFT, CAM_FRONT_RIGHT, CAM_BACK, CAM_BACK_LEFT, CAM_BACK_RIGHT]
classes: [Car, Pedestrian, Cyclist]
min_lidar_points: 1    # as data=nuscenes: boxes without a LiDAR point are dropped (counted)
splits: {train: train, val: val, test: val}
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
