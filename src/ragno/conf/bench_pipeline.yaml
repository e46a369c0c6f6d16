# ragno bench pipeline [data=kitti data.root=PATH split=trainval] [model=cam_few] [scale=cpu]: seconds per
# sample of each stage of the training input pipeline (read, field of view, trim, each augmentation stage,
# voxelise, targets, collate) on one thread, samples/s per core, the configured network's training rate
# on a real batch, and the DataLoader workers a trainer needs. Any train override applies.
defaults:
  - train
  - _self_
  - override hydra/job_logging: stdout

split: train          # a data.splits entry (train | val | test); KITTI-format data: any ImageSets name (trainval) or a split file
objective: null        # not a training run: nothing for a sweeper (train's val/mAP)

bench:
  threads: 1          # torch threads of the pipeline (1: a DataLoader worker's); null = torch's default, auto = all cores
  frames: null        # the first N frames of the split; null: all of it, at most max_frames
  max_frames: 50
  repeats: 2          # epochs over those frames (keys (epoch, index) in the training sampler's order)
  warmup: 1           # untimed samples first (imports, first-call caches)
  clock: cpu          # cpu: CPU seconds of this process (a core's time, whatever else runs) | wall: elapsed seconds
  model: true         # also time the network's training step (forward + backward) on the first batch of the pipeline
  model_threads: null # torch threads of that step; null = bench.threads
  model_warmup: 1     # untimed steps first
  model_steps: 3      # timed steps (the median counts)
  gpu_samples_per_s: null  # a GPU trainer's samples/s (the figure `ragno bench model bench.device=cuda` prints):
                           # adds its worker estimate; null = not printed
  progress: true      # a progress bar on a terminal
  json: null          # PATH: write every figure to this JSON file

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    name: bench_pipeline
