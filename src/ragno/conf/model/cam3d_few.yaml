# @package _global_
# Cam3D_few (PAPER.md "Configurations"): trained keeping a random 20-40 % of the laser layers.
# Command-line choices win: model=cam3d_few fusion=... merge=... trim=... are valid.
defaults:
  - override /backbone: resnet18_fpn
  - override /encoder: ndt
  - override /fusion: concat
  - override /trim: layers
preset: Cam3D_few
net:
  modality: image
