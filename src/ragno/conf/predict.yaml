# ragno predict: a checkpoint's proposals on every frame of a split, as KITTI label files and JSON.
#   ragno predict ckpt=RUN_DIR/checkpoints/last.ckpt                   (synthetic val)
#   ragno predict ckpt=PATH data=kitti data.root=ROOT split=test viz=true   (KITTI testing/, no labels)
#   ragno predict ckpt=RUN_DIR layers=8 top_k=40 min_score=0.1
# Writes into the run dir: predictions/<split>/<frame>.txt, predictions/<split>.json, viz/<frame>.png.
# The network, its grid and classes come from the checkpoint; the data and the test-time trim from here.
defaults:
  - data: synthetic
  - override hydra/help: ragno
  - _self_

ckpt: ???            # a checkpoint file, or a run directory (its checkpoints/last.ckpt)
split: val           # a data.splits entry (train | val | test); KITTI-format data: any ImageSets name (trainval) or a split file
layers: null         # keep this many laser layers at test time; null = the unaltered clouds
test_trim: layers    # layers: N evenly spaced layers | uniform: the same share of points | none
                     # (not `trim`: that is the training trim's config group)
top_k: null          # proposals per frame; null = the checkpoint's (20 on KITTI; 40 for nuScenes)
min_score: 0.0       # write only proposals scoring at least this
viz: false           # also viz/<frame>.png: image with the proposal cuboids above a BEV
device: auto         # auto (cuda if available) | cpu | cuda | cuda:N
threads: auto        # CPU: torch intra-op threads; auto = the cores left by num_workers; null = PyTorch's
precision: "32"      # 32 | bf16 | 16 (autocast)
channels_last: auto  # the network's weights in channels-last memory format: true | false | auto (on the CPU; ragno.runtime.speed)
compile: false       # torch.compile the network (dynamic shapes); the summary prints the compile time (ragno.runtime.speed)
batch_size: 1
num_workers: ${data.loader.num_workers}
seed: 0
# The cuboid written for a BEV square (ragno.evaluation.export): l = w = side, this height per class (m, KITTI's
# training means), its bottom on the ground under the square.
height: {Car: 1.53, Pedestrian: 1.76, Cyclist: 1.74}
ground:
  quantile: 0.05     # the ground: this quantile of the heights of the frame's points inside the square,
  min_points: 3      # when it holds at least this many points,
  fallback_z: -1.73  # else this height (m, LiDAR frame; KITTI's Velodyne is 1.73 m above the road)

hydra:
  run:
    dir: outputs/predict/${now:%Y-%m-%d_%H-%M-%S}
  job:
    name: predict
    chdir: false
