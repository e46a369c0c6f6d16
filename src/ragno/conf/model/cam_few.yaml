# @package _global_
# Cam_few (PAPER.md "Configurations"): trained keeping a random 20-40 % of the laser layers.
# Command-line choices win: model=cam_few fusion=... merge=... trim=... are valid.
defaults:
  - override /backbone: resnet18_fpn
  - override /encoder: ndt   # unused under fusion=none; kept so that fusion=concat is one override
  - override /fusion: none
  - override /trim: layers
preset: Cam_few
net:
  modality: image
