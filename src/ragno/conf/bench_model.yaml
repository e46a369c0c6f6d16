# ragno bench model [model=cam3d_few ...]: parameters, forward and forward+backward time per
# sample at the paper's scale (crop 256 x 256 + grid 800 x 800) and full-frame inference
# (1242 x 375 image + 800 x 800 grid), on random voxels. Any train override applies.
defaults:
  - train
  - _self_
  - override hydra/job_logging: stdout

voxel:
  cell: 0.0625         # the paper's grid (800 x 800) unless overridden
net:
  width: 64
bench:
  device: cpu          # cpu | cuda
  threads: 1           # CPU threads (null = torch's default)
  precision: "32"      # "32" | "bf16" (autocast)
  channels_last: false
  voxels: 20000        # non-empty voxels of a sample (a full KITTI frame in view: ~13-15k)
  crop: [256, 256]     # training sample (H, W)
  full: [375, 1242]    # full frame (H, W)
  repeats: 3

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    name: bench_model
