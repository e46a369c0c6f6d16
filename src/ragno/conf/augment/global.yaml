# The paper's stages (augment=default) and, beyond the paper, a global rotation and scaling of the LiDAR frame
# (OpenPCDet's nuScenes ranges: +-22.5 degrees, x0.95-1.05), the image untouched and its projection following.
# For few real frames (docs/results/real.md, section 3): ragno train data=nuscenes ... augment=global
_target_: ragno.data.augment.Augment
stages:
  - _target_: ragno.data.augment.LabelCrop
    width: 256
    height: 256
    volume_power: 1.0
    max_shift: 0.5
    enabled: ${oc.select:label_crop,true}
  - _target_: ragno.data.augment.GlobalRotation
    max_angle: 22.5     # degrees, uniform in [-max_angle, max_angle]
    p: 1.0
  - _target_: ragno.data.augment.GlobalScaling
    low: 0.95
    high: 1.05
    p: 1.0
  - _target_: ragno.data.augment.HorizontalFlip
    p: 0.5
  - _target_: ragno.data.augment.ColorJitter
    brightness: 0.2
    contrast: 0.2
    saturation: 0.2
    hue: 0.02
    p: 1.0
