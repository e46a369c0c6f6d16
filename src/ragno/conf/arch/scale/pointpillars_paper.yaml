# @package _global_
# arch=pointpillars at the paper's scale: the original's pillars and training (Lang et al. 2019;
# second.pytorch configs/pointpillars/*/xyres_16.proto): 0.16 m pillars, Adam lr 2e-4 with weight
# decay 1e-4, x0.8 every 15 epochs, 160 epochs, batch 2.
# 0.16 m does not divide the 50 m search space: x [0, 49.92) and y [-24.96, 24.96) are the
# largest whole-pillar ranges inside it (312 x 312 pillars; 312 is a multiple of the backbone's
# stride 8); output cells at stride 2: 0.32 m, 156 x 156 (the original's anchor stride).
voxel:
  x_range: [0.0, 49.92]
  y_range: [-24.96, 24.96]
  cell: 0.16
  out_stride: 2
optim:
  lr: 2.0e-4
  weight_decay: 1.0e-4
  schedule: step
  step_epochs: 15
  gamma: 0.8
trainer:
  max_epochs: 160
data:
  loader:
    batch_size: 2
