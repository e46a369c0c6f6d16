# @package _global_
# arch=pointpillars at CPU scale: 0.25 m pillars over the whole search space (200 x 200, a multiple
# of the backbone's stride 8; output cells 0.5 m, 100 x 100, as fine as R-AGNO-RPN's at scale=cpu),
# Adam at 2e-3 with the original's step schedule scaled to the run: x0.8 every epoch (the original
# decays ~10.7 times over its 160 epochs; here once per epoch of scale=cpu's 8), net.width of
# scale=cpu. Batch-norm momentum 0.1 (PyTorch's, as R-AGNO-RPN's FPN): the original's 0.01 leaves the running statistics far from
# the data after a few hundred steps, and evaluation uses them.
voxel:
  cell: 0.25
  x_range: [0.0, 50.0]
  y_range: [-25.0, 25.0]
  out_stride: 2
arch:
  bn_momentum: 0.1
trainer:
  gradient_clip_val: null   # the original recipe as before (scale=cpu clips R-AGNO-RPN's gradients)
optim:
  lr: 2.0e-3
  weight_decay: 1.0e-4
  schedule: step
  step_epochs: 1
  gamma: 0.8
