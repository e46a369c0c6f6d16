# ragno data inspect: look at a split before training.
#   ragno data inspect data=kitti data.root=PATH [split=val] [index=3 | index=[0,2]] [out=DIR]
defaults:
  - data: kitti
  - voxel: paper
  - override hydra/job_logging: stdout
  - override hydra/help: ragno
  - _self_

split: train        # a data.splits entry (train | val | test); KITTI-format data: any ImageSets name (trainval) or a split file
index: null         # a frame index, a list of indices, or null for every frame of the split
layers: null        # keep this many evenly spaced laser layers (as eval.layers does), null = all
out: null           # folder for one PNG per frame (image with main points by layer + BEV with boxes)
seed: 0

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    name: inspect
    chdir: false
