# @package _global_
# 3D_few (PAPER.md "Configurations"): trained keeping a random 20-40 % of the laser layers.
# Command-line choices win: model=3d_few fusion=... merge=... trim=... are valid.
defaults:
  - override /backbone: none
  - override /encoder: ndt
  - override /fusion: none
  - override /trim: layers
preset: 3D_few
net:
  modality: lidar
