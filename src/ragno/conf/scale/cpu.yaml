# @package _global_
# A scaled-down model and grid for CPU runs: 0.125 m cells (400 x 400 input, 100 x 100 output cells
# of 0.5 m), width 16, 8 epochs, one-cycle max lr 3e-3. The same code and components as the paper's
# scale. Measured for the default `ragno train` (250 synthetic frames, Cam_few) on this 2-core CPU:
# 9.1 min with the data generation, validation AP Car 17 %; 0.25 m cells (1 m output cells) trained
# in 6.5 min but reached Car 8 %, and 10 epochs at 0.125 m (Car 29-37 %) take over 11 minutes.
voxel:
  cell: 0.125
net:
  width: 16
optim:
  lr: 3.0e-3
trainer:
  max_epochs: 8
