# Ablation (PAPER.md): keep a random 20-40 % of the points, chosen uniformly instead of by layer.
_target_: ragno.data.trim.UniformTrim
min_fraction: 0.2
max_fraction: 0.4
