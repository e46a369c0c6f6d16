# @package _global_
# Cam3D_all (PAPER.md "Configurations"): trained on unaltered clouds.
# Command-line choices win: model=cam3d_all fusion=... merge=... trim=... are valid.
defaults:
  - override /backbone: resnet18_fpn
  - override /encoder: ndt
  - override /fusion: concat
  - override /trim: none
preset: Cam3D_all
net:
  modality: image
