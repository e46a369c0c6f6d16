# The study of docs/results at one reduced CPU scale, the same for every model: the default
# `ragno train` scale (scale=cpu: 0.125 m input cells, width 16, 8 epochs, one-cycle max lr 3e-3, the recipe
# of docs/results/learning.md) on 250 synthetic hdl64 KITTI-format frames (200 train / 50 val), every run
# trained with seeds 0, 1 and 2 (study.seeds) and every finding judged over them.
name: paper_cpu
# Overrides of every training run (and the data of every KITTI-format evaluation).
data: [data=synthetic, data.frames=250, data.val_fraction=0.2, data.sensor=hdl64, data.seed=0]
# Validation at epochs 4 and 8 only: the report scores last.ckpt with ragno eval; the other epochs'
# passes only fed best.ckpt and the run's curves.
train: [scale=cpu, trainer.check_val_every_n_epoch=4]
seeds: [0, 1, 2]           # each run once per seed (seed=K is added to its command); any list: study.seeds=[0]
# The nuScenes-format set (evaluation only): `ragno data synth format=nuscenes`, hdl32 + six cameras.
transfer: {frames: 20, sensor: hdl32, seed: 1, val_fraction: 0.0, frames_per_scene: 10}
runs:                      # name -> the overrides that make it
  cam3d_all: [model=cam3d_all]
  cam3d_few: [model=cam3d_few]
  cam_all: [model=cam_all]
  cam_few: [model=cam_few]
  3d_all: [model=3d_all]
  3d_few: [model=3d_few]
  pp_all: [model=pp_all]
  pp_few: [model=pp_few]
  cam_few_merge_max: [model=cam_few, merge=max]
  cam_few_trim_uniform: [model=cam_few, trim=uniform]
  cam_few_fusion_late: [model=cam_few, fusion=late]
  3d_all_crop: [model=3d_all, label_crop=true]   # the paper's 256 x 256 label crops instead of whole frames (scale=cpu's)
evals:                     # name -> runs compared in one table and figure, and eval overrides
  presets:
    title: "All eight presets by number of test layers (the paper's Table and Figure)"
    runs: [pp_all, pp_few, 3d_all, 3d_few, cam3d_all, cam3d_few, cam_all, cam_few]
    overrides: [eval.layers=auto]
  merge:
    title: "FPN merge: softmax vs max (Cam_few)"
    runs: [cam_few, cam_few_merge_max]
    overrides: [eval.layers=auto]
  trim:
    title: "Training trim: layers vs uniform points (Cam_few), tested on layers"
    runs: [cam_few, cam_few_trim_uniform]
    overrides: [eval.layers=auto]
  fusion:
    title: "Fusion: none (Cam_few) vs concat (Cam3D_few) vs late, same settings"
    runs: [cam_few, cam3d_few, cam_few_fusion_late]
    overrides: [eval.layers=auto]
  crop:
    title: "Training on whole frames (scale=cpu) vs on the paper's 256 x 256 label crops (3D_all, flip and jitter kept)"
    runs: [3d_all, 3d_all_crop]
    overrides: ["eval.layers=[64,8]"]
  transfer:
    title: "Transfer: KITTI-format-trained models on the nuScenes-format set (top 40, unaltered clouds)"
    runs: [pp_all, pp_few, 3d_all, 3d_few, cam3d_all, cam3d_few, cam_all, cam_few]
    overrides: [eval.layers=null, eval.topk=40]
    transfer: true
# A hand-written discussion of the results, included in the report when the file exists.
discussion: docs/results/discussion.md
# The real-KITTI fit: one model trained on the real frames alone (split `trainval` of the folder),
# evaluated on the same frames (training AP near 1 for the classes present), and drawn by
# `ragno predict viz=true`. Skipped (the report says so) when the folder is not there.
real:
  root: ${oc.env:RAGNO_REAL_DATA,null}   # the folder that holds kitti/ (the project's real sample frames)
  subdir: kitti
  split: trainval
  # Full frames (no crop, no flip), 200 epochs of 3 batches of 2, gradient norm clipped at 10 (as
  # OpenPCDet's recipes). Measured: AP 1.0 for every class from epoch 99 of 200 on; 150 epochs found one
  # of the two pedestrians; 100 epochs without clipping, neither.
  train: [model=cam3d_all, scale=cpu, augment=none, trainer.max_epochs=200, trainer.gradient_clip_val=10,
          data.loader.batch_size=2, trainer.check_val_every_n_epoch=25, seed=0, data.loader.num_workers=0]
  eval: ["eval.layers=[64,32,16,8]"]
  predict: []
