# The learning study of docs/results/learning.md: why R-AGNO-RPN trailed PointPillars at the CPU
# scale, and the recipe that fixed it. Every arm trains on the same 250 synthetic frames (200 train /
# 50 val) at scale=cpu (whose recipe this study settled) plus the arm's overrides; the "paper recipe"
# overrides put back what scale=cpu changed. Resumable: `ragno study study=learning` again continues.
#   ragno study study=learning out=outputs/learning report=docs/results
#   ragno study study=learning study.only=[3d_all,pp_all]        (just those arms, then the report)
name: learning
kind: learning
data: [data=synthetic, data.frames=250, data.val_fraction=0.2, data.sensor=hdl64, data.seed=0]
# net.prior=0.01: the prior every arm ran with before scale=cpu took 0.1 (the "prior" question); the *_prior01 arms set 0.1.
train: [scale=cpu, net.prior=0.01]
seeds: [0, 1, 2]
eval_layers: [64, 8]
only: []               # run just these arms (names; 3d_all/seed0: one training; 3d_all_legacy*: a prefix); [] = every arm
arms:
  # The recipe against PointPillars, three seeds each (the targets), with the fixed initialisation
  # (net.init=default: variance-preserving FPN top-down convolutions, regression head starting at (0, 0, 2 m)).
  3d_all: [model=3d_all]
  pp_all: [model=pp_all]          # PointPillars' own network: net.init does not touch it
  cam_few: [model=cam_few]
  cam3d_few: [model=cam3d_few]
  # tests/test_learning.py's AP-floor run (48 small frames, 30 epochs, one thread), over seeds: the floor.
  floor_3d_all:
    overrides: [model=3d_all, threads=1, trainer.max_epochs=30, trainer.check_val_every_n_epoch=30]
    data: &floor_data [data=synthetic, data.frames=48, data.val_fraction=0.25, data.workers=1, data.sim.image_width=310,
                       data.sim.image_height=94, data.sim.azimuth_res_deg=0.5, data.loader.num_workers=0]
  # The same before the initialisation fix (net.init=legacy): the out4 pyramid started at RMS ~12 and s at up to ~90 m.
  3d_all_legacy: [model=3d_all, net.init=legacy]
  cam_few_legacy: [model=cam_few, net.init=legacy]
  cam3d_few_legacy: [model=cam3d_few, net.init=legacy]
  floor_3d_all_legacy:
    overrides: [model=3d_all, net.init=legacy, threads=1, trainer.max_epochs=30, trainer.check_val_every_n_epoch=30]
    data: *floor_data
  # Screens on the legacy initialisation (one seed each).
  # The paper's own peak lr (1e-3): the heads' gradients spiked to 400-700 in the first 30 steps at 3e-3.
  3d_all_legacy_lr1e-3: {overrides: [model=3d_all, net.init=legacy, optim.lr=1.0e-3], seeds: [0]}
  # The (dx, dy) offsets were not learned (ragno diagnose): the voxel mean's place inside its output cell as 2 more inputs.
  3d_all_legacy_subcell: {overrides: [model=3d_all, net.init=legacy, encoder.subcell=true], seeds: [0]}
  # CenterPoint's starting score 0.1 instead of 0.01.
  3d_all_legacy_prior01: {overrides: [model=3d_all, net.init=legacy, net.prior=0.1], seeds: [0]}
  # Is something wrong? Fit 20 training frames (no augmentation, 100 epochs), scored on those frames.
  overfit20:
    overrides: [model=3d_all, augment=none, trainer.max_epochs=100, trainer.check_val_every_n_epoch=25]
    data: [data=synthetic, data.frames=25, data.val_fraction=0.2, data.sensor=hdl64, data.seed=0]
    eval_split: train
    seeds: [0]
  # Before: 3D_all with the paper's recipe (and the legacy init: the state before this study); then one change at a time put back.
  3d_all_paper: {overrides: [model=3d_all, net.init=legacy, label_crop=true, optim.pct_start=0.3, trainer.gradient_clip_val=null,
                             net.size=linear], seeds: [0]}
  # The other presets (the Pedestrian / Cyclist targets hold for every preset).
  3d_few: [model=3d_few]
  cam_all: [model=cam_all]
  cam3d_all: [model=cam3d_all]
  pp_few: [model=pp_few]
  # Each change of scale=cpu taken back alone.
  3d_all_crop: {overrides: [model=3d_all, label_crop=true], seeds: [0]}
  3d_all_warmup30: {overrides: [model=3d_all, optim.pct_start=0.3], seeds: [0]}
  3d_all_noclip: {overrides: [model=3d_all, trainer.gradient_clip_val=null], seeds: [0]}
  3d_all_linear: {overrides: [model=3d_all, net.size=linear], seeds: [0]}
  # More questions of the issue, one seed each (screens: a difference under ~2 x the seed std means nothing).
  3d_all_subcell: {overrides: [model=3d_all, encoder.subcell=true], seeds: [0]}
  3d_all_prior01: [model=3d_all, net.prior=0.1]   # three seeds: the one screen far outside the noise
  # The prior 0.1 on every other preset and on the AP-floor run, three seeds each (is it the new default?).
  cam_few_prior01: [model=cam_few, net.prior=0.1]
  cam3d_few_prior01: [model=cam3d_few, net.prior=0.1]
  3d_few_prior01: [model=3d_few, net.prior=0.1]
  floor_3d_all_prior01:
    overrides: [model=3d_all, net.prior=0.1, threads=1, trainer.max_epochs=30, trainer.check_val_every_n_epoch=30]
    data: *floor_data
  cam_all_prior01: [model=cam_all, net.prior=0.1]
  cam3d_all_prior01: [model=cam3d_all, net.prior=0.1]
  3d_all_radius1: {overrides: [model=3d_all, targets.min_radius=1], seeds: [0]}
  3d_all_width32: {overrides: [model=3d_all, net.width=32], seeds: [0]}
  3d_all_pfn: {overrides: [model=3d_all, encoder=pfn, voxel.max_group=32], seeds: [0]}
  3d_all_regmerge: {overrides: [model=3d_all, net.reg_merge=heatmap], seeds: [0]}
  3d_all_12ep: {overrides: [model=3d_all, trainer.max_epochs=12], seeds: [0]}
  # The optimiser on the fixed init: the paper's peak lr; Adam's L2 weight decay of PointPillars' recipe.
  3d_all_lr1e-3: {overrides: [model=3d_all, optim.lr=1.0e-3], seeds: [0]}
  3d_all_wd1e-4: {overrides: [model=3d_all, optim.weight_decay=1.0e-4], seeds: [0]}
  # Data: a larger label crop (40 m instead of 32 m at 0.125 m cells); the crop's label chosen uniformly
  # instead of ~ volume^-1 (the paper's class sampling: small objects are picked more often).
  3d_all_crop320: {overrides: [model=3d_all, label_crop=true, augment.stages.0.width=320, augment.stages.0.height=320], seeds: [0]}
  3d_all_crop_uniform: {overrides: [model=3d_all, label_crop=true, augment.stages.0.volume_power=0], seeds: [0]}
  # The seed spread of 3D_all with the prior 0.1 (2.8 mAP points, over the target's 2), three seeds each: an
  # exponential moving average of the weights (decay 0.99: ~2 of the 8 epochs' 50 steps); 12 epochs instead of 8;
  # and the same trained models scored on 250 validation frames (the 50 and 200 more from the same simulator,
  # frames 200-449) instead of 50: how much of the spread is the small validation set's.
  3d_all_prior01_ema: [model=3d_all, net.prior=0.1, ema=0.99]
  3d_all_prior01_12ep: [model=3d_all, net.prior=0.1, trainer.max_epochs=12]
  3d_all_prior01_val250: {runs_of: 3d_all_prior01, eval_data: &val250 [data=synthetic, data.frames=450, data.val_fraction=0.5556,
                                                                      data.sensor=hdl64, data.seed=0]}
  pp_all_val250: {runs_of: pp_all, eval_data: *val250}
  3d_all_prior01_12ep_val250: {runs_of: 3d_all_prior01_12ep, eval_data: *val250}
  # 12 epochs on the other presets of the spread target (is it the new default of scale=cpu?).
  cam_few_prior01_12ep: [model=cam_few, net.prior=0.1, trainer.max_epochs=12]
  cam3d_few_prior01_12ep: [model=cam3d_few, net.prior=0.1, trainer.max_epochs=12]
  pp_all_12ep: [model=pp_all, trainer.max_epochs=12]
  cam_few_prior01_val250: {runs_of: cam_few_prior01, eval_data: *val250}
  cam3d_few_prior01_val250: {runs_of: cam3d_few_prior01, eval_data: *val250}
  # The BEV Base's 4x reduction at once on a sparse grid: Base stride 2 (no max-pool) on 0.25 m input cells,
  # the same 0.5 m output cells.
  3d_all_base2: {overrides: [model=3d_all, net.base_stride=2, voxel.out_stride=2, voxel.cell=0.25], seeds: [0]}
questions:
  targets:
    title: "The recipe against PointPillars (scale=cpu, 8 epochs, net.prior=0.1)"
    text: >
      The targets: 3D_all mAP >= PP_all's; Cam_few and Cam3D_few >= 0.9 x PP_all's; Pedestrian and Cyclist
      AP > 0 and within 15 points of PP_all's; seed std <= 2 mAP points (3D_all, Cam_few, Cam3D_few, PP_all).
    arms: [pp_all, 3d_all_prior01, cam_few_prior01, cam3d_few_prior01, pp_few, 3d_few_prior01, cam_all_prior01, cam3d_all_prior01]
  targets_prior001:
    title: "The same with the prior 0.01 (the recipe before the prior question)"
    arms: [pp_all, 3d_all, cam_few, cam3d_few, pp_few, 3d_few, cam_all, cam3d_all]
  init:
    title: "The initialisation defect: the same presets with net.init=legacy (before the fix)"
    arms: [3d_all_legacy, 3d_all, cam_few_legacy, cam_few, cam3d_few_legacy, cam3d_few, floor_3d_all_legacy, floor_3d_all]
  legacy:
    title: "Screens on the legacy initialisation (one seed each)"
    arms: [3d_all_legacy, 3d_all_legacy_lr1e-3, 3d_all_legacy_subcell, 3d_all_legacy_prior01]
  recipe:
    title: "What changed: 3D_all with the paper's recipe, then each change of scale=cpu taken back alone"
    arms: [3d_all_paper, 3d_all, 3d_all_crop, 3d_all_warmup30, 3d_all_noclip, 3d_all_linear]
  more:
    title: "More of the issue's questions on 3D_all, one seed each (screens)"
    arms: [3d_all, 3d_all_subcell, 3d_all_prior01, 3d_all_radius1, 3d_all_width32, 3d_all_base2, 3d_all_pfn, 3d_all_regmerge, 3d_all_12ep]
  optimiser:
    title: "The optimiser on the fixed initialisation (3D_all, one seed each: screens)"
    arms: [3d_all, 3d_all_lr1e-3, 3d_all_warmup30, 3d_all_noclip, 3d_all_wd1e-4]
  data:
    title: "Data: whole frames against the paper's label crop, a larger crop, and the crop's class sampling (3D_all, one seed each)"
    arms: [3d_all, 3d_all_crop, 3d_all_crop320, 3d_all_crop_uniform]
  prior:
    title: "The heads' prior score: 0.01 (the paper's, RetinaNet's) against CenterPoint's 0.1, three seeds each"
    arms: [3d_all, 3d_all_prior01, cam_few, cam_few_prior01, cam3d_few, cam3d_few_prior01, 3d_few, 3d_few_prior01,
           cam_all, cam_all_prior01, cam3d_all, cam3d_all_prior01, floor_3d_all, floor_3d_all_prior01]
  spread:
    title: "The seed spread (target: std <= 2 mAP points): an EMA of the weights, 12 epochs, 250 validation frames instead of 50"
    text: >
      Three seeds each. The *_val250 rows score the very checkpoints of the row above them on 250 validation frames
      (frames 200-449 of the same simulator: the 50 of every other table and 200 more): the same models, a larger sample.
    arms: [3d_all_prior01, 3d_all_prior01_ema, 3d_all_prior01_12ep, 3d_all_prior01_val250, 3d_all_prior01_12ep_val250,
           pp_all, pp_all_12ep, pp_all_val250, cam_few_prior01, cam_few_prior01_12ep, cam_few_prior01_val250,
           cam3d_few_prior01, cam3d_few_prior01_12ep, cam3d_few_prior01_val250]
  overfit:
    title: "Is something wrong? 3D_all fitted to 20 frames and scored on them"
    arms: [overfit20]
  floor:
    title: "The AP-floor test's training (tests/test_learning.py: 48 small frames, 30 epochs), over seeds: with the prior 0.1 (the test's) and 0.01"
    arms: [floor_3d_all_prior01, floor_3d_all]
curves: [pp_all, 3d_all_prior01, cam_few_prior01, cam3d_few_prior01, 3d_all, 3d_all_legacy]
diagnose: [3d_all, 3d_all_legacy]
discussion: docs/results/learning_discussion.md
