# ragno train: the default is data=synthetic model=cam_few at CPU scale.
#   ragno train model=cam3d_few data=kitti data.root=PATH        (paper scale: scale=paper)
#   ragno train -m fusion=concat,none merge=max,softmax          (a sweep)
defaults:
  - data: synthetic
  - voxel: paper
  - trim: layers
  - sampling: none    # gt: ground-truth sampling (copy-paste) for few real frames
  - augment: default
  - backbone: resnet18_fpn
  - encoder: ndt
  - fusion: none
  - merge: softmax
  - trainer: default
  - arch: rpn         # the network: rpn (R-AGNO-RPN from the groups above) | pointpillars (model=pp_all sets it)
  - refine: none      # the second stage: none (the RPN's squares) | points (oriented 3D boxes: conf/refine/points.yaml)
  - search: null      # -m search=recipe: an Optuna search over the recipe (conf/search/recipe.yaml, ragno[cluster])
  - _self_            # before the preset and the scale, so that they set preset, net, optim, trainer
  - model: cam_few
  - scale: ${data}
  - optional arch/scale@_global_: ${arch}_${oc.select:scale,${data}}  # an arch's own recipe at a scale (conf/arch/scale/)
  - override hydra/help: ragno

preset: Cam_few       # set by model=...
net:
  width: 64           # w: channels of the per-voxel features, FPN cores (base) and heads
  layers: 2           # linear layers of the encoder and the fusion
  modality: image     # fusion=none: which modality reaches the BEV (image: Cam, lidar: 3D)
  prior: 0.01         # the classification head's starting score (RetinaNet's 0.01; CenterPoint's bias -2.19 is 0.1)
  init: default       # default: variance-preserving FPN top-down convs, regression head starting at
                      # (0, 0, 2 m) | legacy: ragno's init before the learning study (docs/results/learning.md)
  base_stride: 4      # the BEV FPN core's Base reduction: 4 (the paper: 7x7 stride-2 conv + max-pool) | 2 (no
                      # max-pool) | 1 (conv at stride 1); voxel.out_stride must equal it (a measured option,
                      # docs/results/learning.md: net.base_stride=2 voxel.out_stride=2 voxel.cell=0.25 at scale=cpu)
  reg_merge: same     # the regression head's merge of its scales: same (its merge op, the paper) | heatmap | mean
  size: linear        # the regression head's side code: linear (s in m, the paper) | log (log s, CenterPoint's;
                      # the heatmap loss then compares log sides)
optim:
  lr: 1.0e-3          # one-cycle maximum
  weight_decay: 0.0
  one_cycle: true
  pct_start: 0.3
  schedule: null      # one_cycle | step | constant; null: one_cycle (optim.one_cycle=true) or constant
  step_epochs: 15     # schedule=step: lr *= gamma every step_epochs epochs (PointPillars: 0.8 every 15)
  gamma: 0.8
targets:              # the class heatmaps' Gaussians (CenterNet's radius, ragno.data.targets)
  min_overlap: 0.1    # IoU of the radius formula
  min_radius: 2       # smallest radius, in output cells
  ignore: true        # no heatmap loss inside IGNORE boxes (trucks, buses, barriers, ...: other classes that a
                      # proposal may hit without an error); false: they are background (ragno.data.targets)
loss:
  _target_: ragno.models.losses.RPNLoss
  cls_weight: 1.0
  reg_weight: 1.0
label_crop: true      # train on the paper's 256 x 256 label crops (augment stage 0); false: whole frames (scale=cpu)
top_k: 20             # proposals per sample (KITTI 20, nuScenes 40)
seed: 0
objective: val/mAP    # the final metric that `ragno train` returns to Hydra: what a sweeper (search=recipe) maximises
init: null            # fine-tune: start the network from this run's weights (a checkpoint file or a run directory,
                      # its checkpoints/last.ckpt); optimiser, schedule and epochs start afresh. The config must build
                      # the same network (the same preset and scale); a tensor that differs stops the run, naming it
freeze: []            # components that do not train (their batch norms keep their statistics): image_branch, encoder,
                      # fusion, bev_core, cls_head, reg_head (R-AGNO-RPN); PointPillars: encoder, backbone, cls_head, box_head
ckpt_path: null       # resume from this checkpoint (same step, optimiser and scheduler state);
                      # `last`: this run dir's checkpoints/last.ckpt (with hydra.run.dir=<the run's dir>)
checkpoint_every_n_steps: null  # also refresh checkpoints/last.ckpt every N steps (mid-epoch kills lose < N)
# Divergence (ragno.runtime.guard): a step with a non-finite loss term or gradient (fp16's skipped steps aside),
# or a loss above factor x the median of the last `window` steps (after `warmup` steps), stops the run before the
# step is taken, naming the step, the terms and the last good checkpoint; exit status 3. guard=null: off.
guard: {factor: 100.0, window: 50, warmup: 20}
threads: auto         # CPU runs: torch intra-op threads; auto = the cores left by data.loader.num_workers
                      # (oversubscribed cores slow training many times over); null = PyTorch's default
channels_last: auto   # the network's weights in channels-last memory format (its convolutions' outputs follow):
                      # true | false | auto = on the CPU, where it is faster (ragno.runtime.speed)
ema: null            # an exponential moving average of the weights with this decay (e.g. 0.99: ~100 steps), updated
                      # every step; validation, checkpoints and the final weights are the average's. null: off
compile: false        # torch.compile the network (dynamic shapes); the log and metrics.json (compile_s) give the
                      # compile time: the first step less the later ones' median (ragno.runtime.speed: off by default)

hydra:
  job:
    name: train
    chdir: false
  callbacks:
    sweep_summary:    # -m: summary.json / summary.csv of every job's final metrics in the sweep dir
      _target_: ragno.tasks.sweep.SweepSummary
