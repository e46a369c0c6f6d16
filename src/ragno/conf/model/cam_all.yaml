# @package _global_
# Cam_all (PAPER.md "Configurations"): trained on unaltered clouds.
# Command-line choices win: model=cam_all fusion=... merge=... trim=... are valid.
defaults:
  - override /backbone: resnet18_fpn
  - override /encoder: ndt   # unused under fusion=none; kept so that fusion=concat is one override
  - override /fusion: none
  - override /trim: none
preset: Cam_all
net:
  modality: image
