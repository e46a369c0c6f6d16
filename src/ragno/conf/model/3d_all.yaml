# @package _global_
# 3D_all (PAPER.md "Configurations"): trained on unaltered clouds.
# Command-line choices win: model=3d_all fusion=... merge=... trim=... are valid.
defaults:
  - override /backbone: none
  - override /encoder: ndt
  - override /fusion: none
  - override /trim: none
preset: 3D_all
net:
  modality: lidar
