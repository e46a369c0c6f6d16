# @package _global_
# A scaled-down model and grid for CPU runs: 0.25 m cells (200 x 200 input, 50 x 50 output),
# width 16, 10 epochs. The same code and components as the paper's scale.
voxel:
  cell: 0.25
net:
  width: 16
optim:
  lr: 2.0e-3
trainer:
  max_epochs: 10
