# Synthetic street scenes (ragno.data.synthetic): a KITTI dataset generated on first use into
# ROOT/<fingerprint of the generator config> and read by the KITTI reader, the same code path as
# data=kitti. Another sensor, seed, size of images, ... gets another folder; more frames extend it.
# Default 250 frames (200 train + 50 val) of hdl64: measured 2.2 frames/s per CPU core (simulation
# 0.42 s + writing 0.04 s per frame), so about 1 minute on 2 idle cores, 2 minutes on one.
name: synthetic
root: ${oc.env:RAGNO_CACHE,'~/.cache/ragno'}/synthetic   # cache folder (RAGNO_CACHE or ~/.cache/ragno)
frames: 250            # train + val
val_fraction: 0.2      # the last frames are val
sensor: hdl64          # hdl64 | hdl32 | vlp16 (set num_layers to match: 64 | 32 | 16)
seed: 0
sim:                 # simulator options (ragno.data.synthetic.SimConfig); null = the simulator's default
  image_width: null        # KITTI camera (1242 x 375); intrinsics scale with the width
  image_height: null
  surround_width: null     # each of the six nuScenes cameras (1600 x 900)
  surround_height: null
  num_labelled: null       # [min, max] cars + pedestrians + cyclists per frame
  num_distractors: null    # [min, max] poles, trees, bins, trailers, van-like shapes per frame
  class_weights: null      # relative frequency of Car, Pedestrian, Cyclist
  min_distance: null       # object centres from the ego (m)
  max_distance: null
  front_fraction: null     # share of objects in the front camera's view
  elevations_deg: null     # replaces the preset's elevation table (top laser first)
  azimuth_res_deg: null    # replaces the preset's azimuth step (deg)
  range_noise: null        # m
  dropout: null            # probability of a lost return
  max_slope: null          # ground slope (rise / run)
  roughness: null          # ground undulation (m)
  object_sizes: null       # kitti | nuscenes: size statistics of the labelled classes
  object_return: null      # [dark_fraction, falloff_m]: ray drop on objects (SimConfig.object_return)
  intensity_scale: null    # factor on every return's intensity
  image_brightness: null   # gain of the rendered images
  image_saturation: null   # colour saturation of the rendered images (0: grey)
  open_fraction: null      # chance that a building block is left out (open ground: car parks, plazas); null = 0, closed canyons
workers: 0             # generation processes, 0 = one per CPU core
camera: image_2
num_layers: 64         # lasers of the sensor (checked against it)
classes: [Car, Pedestrian, Cyclist]
class_map: {Car: Car, Van: Car, Pedestrian: Pedestrian, Cyclist: Cyclist}   # other types: ignore boxes
layer_method: auto
splits: {train: train, val: val, test: val}   # ImageSets of the generated dataset (no unlabelled test set)
split_arg: split
any_split: true       # split= may also be any other ImageSets name (trainval, ...) or a split file path
reader:
  _target_: ragno.data.synthetic.cache.SyntheticKitti
  _partial_: true
  root: ${..root}
  frames: ${..frames}
  val_fraction: ${..val_fraction}
  sensor: ${..sensor}
  seed: ${..seed}
  sim: ${..sim}
  workers: ${..workers}
  camera: ${..camera}
  classes: ${..classes}
  class_map: ${..class_map}
  layer_method: ${..layer_method}
  num_layers: ${..num_layers}
loader:
  batch_size: 4
  val_batch_size: 1
  num_workers: 2
  pin_memory: true
  persistent_workers: false
