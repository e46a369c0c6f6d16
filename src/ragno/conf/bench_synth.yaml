# ragno bench synth: simulator speed, frames per second per core (aim: >= 2 for hdl64 + the KITTI camera).
defaults:
  - override hydra/job_logging: stdout
  - override hydra/help: ragno
  - _self_

frames: 10
sensor: hdl64       # hdl64 | hdl32 | vlp16
cameras: kitti      # kitti (one camera) | nuscenes (six cameras)
seed: 0

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    name: bench_synth
    chdir: false
