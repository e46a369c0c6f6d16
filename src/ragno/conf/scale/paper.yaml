# @package _global_
# The paper's scale (PAPER.md "Training"): 800 x 800 grid of 0.0625 m, width 64, 256 x 256 crops,
# Adam + one-cycle with max lr 1e-3, 100 epochs. For GPUs.
voxel:
  cell: 0.0625
net:
  width: 64
optim:
  lr: 1.0e-3
trainer:
  max_epochs: 100
