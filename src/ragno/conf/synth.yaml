# ragno data synth: simulated street scenes (LiDAR + cameras) written as a KITTI or nuScenes dataset.
#   ragno data synth out=DIR [format=kitti|nuscenes] [frames=N] [sensor=hdl64|hdl32|vlp16] [seed=S]
#                    [val_fraction=0.2] [workers=1] [sim.image_width=621 ...]
# Resumable: run it again (with the same options, or more frames) to finish or extend DIR.
defaults:
  - override hydra/job_logging: stdout
  - override hydra/help: ragno
  - _self_

out: ???             # dataset folder (created; must be empty or hold a dataset of the same config)
format: kitti        # kitti (training/, ImageSets/) | nuscenes (v1.0-mini tables + samples/)
frames: 10
sensor: null         # LiDAR preset; null = hdl64 for kitti, hdl32 for nuscenes (which needs 32 lasers)
seed: 0
val_fraction: 0.2    # kitti: the last frames go to ImageSets/val.txt; nuscenes: the last scenes
workers: 1           # processes that simulate frames (0 = one per CPU core)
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
nuscenes:
  version: v1.0-mini
  frames_per_scene: 10

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    name: synth
    chdir: false
