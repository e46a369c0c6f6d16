# No augmentation (the field-of-view filter still applies to every sample).
_target_: ragno.data.augment.Augment
stages: []
