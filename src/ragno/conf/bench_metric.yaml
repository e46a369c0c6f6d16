# ragno bench metric: seconds to evaluate KITTI-val-sized synthetic detections with BEVAveragePrecision.
defaults:
  - override hydra/job_logging: stdout
  - override hydra/help: ragno
  - _self_

frames: 3769
proposals: 20
batch_size: 8
repeats: 3
device: cpu
interpolation: r40    # r40 | r11 | r101
threads: null

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    name: bench_metric
    chdir: false
