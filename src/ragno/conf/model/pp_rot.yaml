# @package _global_
# PP_rot: the standard PointPillars with yaw, as OpenPCDet configures it for KITTI (tools/cfgs/kitti_models/
# pointpillar.yaml; ragno.models.pointpillars_rot): the PFN and 2D backbone of PP_all, two anchors per class and cell
# (0 and 90 deg), rotated-IoU target assignment, SECOND's residuals with the sin difference, a direction classifier,
# rotated NMS at 0.01; OpenPCDet's augmentation (ground-truth sampling of 15 per class, world rotation +-45 deg,
# scaling x0.95-1.05, flip). The baseline of the second stage (refine=points); grid and recipe per scale as PP_all's
# (conf/arch/scale/pointpillars_*).
defaults:
  - override /arch: pointpillars
  - override /backbone: none
  - override /encoder: pfn
  - override /fusion: none
  - override /trim: none
  - override /sampling: gt
preset: PP_rot
net:
  modality: lidar
arch:
  _target_: ragno.models.pointpillars_rot.PointPillarsRot
  anchors:            # per class: OpenPCDet's anchor (l, w, h), its bottom in the LiDAR frame, the IoU thresholds
    Car: {size: [3.9, 1.6, 1.56], bottom: -1.78, matched: 0.6, unmatched: 0.45}
    Pedestrian: {size: [0.8, 0.6, 1.73], bottom: -0.6, matched: 0.5, unmatched: 0.35}
    Cyclist: {size: [1.76, 0.6, 1.73], bottom: -0.6, matched: 0.5, unmatched: 0.35}
  nms_iou: 0.01       # OpenPCDet's KITTI NMS_THRESH
loss:
  _target_: ragno.models.pointpillars_rot.RotAnchorLoss
  cls_weight: 1.0
  reg_weight: 2.0
  dir_weight: 0.2
  alpha: 0.25
  gamma: 2.0
  smooth_l1_beta: 0.1111111111111111
sampling:
  counts: {Car: 15, Pedestrian: 15, Cyclist: 15}
augment:
  stages:
    - _target_: ragno.data.augment.GlobalRotation
      max_angle: 45.0
      p: 1.0
    - _target_: ragno.data.augment.GlobalScaling
      low: 0.95
      high: 1.05
      p: 1.0
    - _target_: ragno.data.augment.HorizontalFlip
      p: 0.5
