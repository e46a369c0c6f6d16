# The _all models: train on unaltered clouds.
_target_: ragno.data.trim.NoTrim
