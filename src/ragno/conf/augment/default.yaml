# PAPER.md "Training": 256 x 256 crop around a label chosen with probability ~ volume^-1 and
# shifted so it is not centred, then a random horizontal flip and colour jitter of the patch.
# Each stage has its own switch (LabelCrop.enabled, HorizontalFlip.p, ColorJitter.p).
_target_: ragno.data.augment.Augment
stages:
  - _target_: ragno.data.augment.LabelCrop
    width: 256
    height: 256
    volume_power: 1.0   # selection weight volume^-volume_power (0 = uniform)
    max_shift: 0.5      # largest shift, fraction of the crop size (<= 0.5 keeps the label inside)
    enabled: ${oc.select:label_crop,true}   # train.yaml's label_crop (scale=cpu: false, whole frames)
  - _target_: ragno.data.augment.HorizontalFlip
    p: 0.5
  - _target_: ragno.data.augment.ColorJitter
    brightness: 0.2
    contrast: 0.2
    saturation: 0.2
    hue: 0.02           # turns
    p: 1.0
