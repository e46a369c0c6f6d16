# @package _global_
# PP_few (PAPER.md "PointPillars baseline (PP_)"): PointPillars with square anchors, trained keeping a random 20-40 % of the laser layers.
# Full frames with a random horizontal flip (the original's training; no label crop, colour jitter
# is irrelevant without an image). Grid and training recipe per scale: conf/arch/scale/.
# Command-line choices win: model=pp_few trim=... data=nuscenes ... are valid.
defaults:
  - override /arch: pointpillars
  - override /backbone: none
  - override /encoder: pfn
  - override /fusion: none
  - override /trim: layers
preset: PP_few
net:
  modality: lidar
loss:
  _target_: ragno.models.pointpillars.AnchorLoss
  cls_weight: 1.0
  reg_weight: 2.0
  alpha: 0.25
  gamma: 2.0
  smooth_l1_beta: 0.1111111111111111
augment:
  stages:
    - _target_: ragno.data.augment.HorizontalFlip
      p: 0.5
