# ragno bench preprocess root=PATH/kitti: median ms per full scan, one CPU thread,
# ragno's voxeliser (NDT features + main points) against spconv's CPU PointToVoxel.
defaults:
  - override hydra/job_logging: stdout
  - override hydra/help: ragno
  - _self_

root: ???           # a KITTI root with training/velodyne/*.bin
threads: 1
repeats: 20
spconv: true

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    name: bench_preprocess
    chdir: false
