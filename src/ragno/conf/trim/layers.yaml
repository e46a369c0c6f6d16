# Training trim of the _few models (PAPER.md): keep a random 20-40 % of the sensor's laser layers.
_target_: ragno.data.trim.LayerTrim
min_fraction: 0.2
max_fraction: 0.4
