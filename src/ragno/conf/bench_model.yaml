# ragno bench model [model=cam3d_few ...]: parameters, layer shapes, forward and forward+backward
# time per sample at the paper's scale (crop 256 x 256 + grid 800 x 800; PointPillars: its 0.16 m
# pillars) and full-frame inference (1242 x 375 image + the grid), on random voxels. Any train
# override applies. compare=[cam_few]: the same for those presets, and a table of full-frame
# times with their ratio (ragno bench model model=pp_all compare=[cam_few]). With bench.flops: FLOPs,
# achieved FLOP/s against the machine's measured matmul / convolution limit, and a table by component.
defaults:
  - train
  - _self_
  - override scale: paper   # the paper's grid and width (R-AGNO: 800 x 800, PP: 0.16 m pillars) unless scale=...
  - override hydra/job_logging: stdout

bench:
  device: cpu          # cpu | cuda
  threads: 1           # CPU threads (null = torch's default)
  precision: "32"      # "32" | "bf16" (autocast)
  channels_last: auto  # the network's weights in channels-last memory format: true | false | auto (on the CPU; ragno.runtime.speed)
  compile: false       # torch.compile the dense stages (ragno.runtime.speed); prints the compile time of the first forward and
                       # training step (their first call less the median of the timed ones); no table by component
  voxels: 20000        # non-empty voxels of a sample (a full KITTI frame in view: ~13-15k)
  crop: [256, 256]     # training sample (H, W)
  full: [375, 1242]    # full frame (H, W)
  repeats: 3
  layers: true         # print each module's output shape and parameters (full-frame sample)
  layer_depth: 3       # modules up to this many levels deep
  flops: true          # FLOPs of each pass (torch FlopCounterMode: matmuls + convolutions, forward and backward),
                       # achieved FLOP/s, and the machine's limit measured in the same run (below); false: times only
  limit_matmul: 2048   # the limit's matmul: [N, N] @ [N, N] float32 (under bench.precision's autocast)
  limit_conv: [128, 200, 200]  # the limit's convolution: 3x3, C -> C, on a [1, C, H, W] map: [C, H, W]
  limit_repeats: 5     # timed runs of each limit op after a warm-up; the limit is the best, the median is shown too
  components: true     # with flops: one full-frame forward split by component (FLOPs, time, FLOP/s, fraction of the limit)
  json: null           # PATH: write every figure (each preset, the limits, the comparison) to this JSON file
compare: null          # other presets to time with the same overrides, e.g. [cam_few]
objective: null        # not a training run: nothing for a sweeper (train's val/mAP)

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    name: bench_model
