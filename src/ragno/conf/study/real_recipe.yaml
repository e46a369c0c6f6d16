# The recipe for few real frames, measured (docs/results/real.md, section 3): 3D_all (the preset that fits the
# real scene, section 1) trained on real keyframes 0-29 of nuScenes scene-0523 and scored on 30-39, over seeds:
# real only or fine-tuned from simulation; the paper's augmentation, + a global rotation and scaling
# (augment=global), + ground-truth sampling (sampling=gt).
#   RAGNO_REAL_DATA=../shared/data ragno study study=real_recipe out=outputs/real_recipe report=docs/results/real_recipe
name: real_recipe
scene: ${oc.env:RAGNO_REAL_DATA,../shared/data}/nuscenes-0523   # a folder holding nuscenes-0523/
# The simulated pretraining set of the fine-tuned runs (as study=real).
data: [data=synthetic_nuscenes, data.frames=50, data.seed=0]
train: [scale=cpu, trainer.check_val_every_n_epoch=4]
seeds: [0, 1, 2]
transfer: null
real_split: &real_split [data=nuscenes, "data.root=${study.scene}", "data.splits.train=[scene-0523:0-29]",
                         "data.splits.val=[scene-0523:30-39]", data.loader.num_workers=2]
real_epochs: &real_epochs trainer.max_epochs=24
runs:
  3d_all_real: {overrides: [*real_epochs, model=3d_all], data: *real_split}
  3d_all_real_global: {overrides: [*real_epochs, model=3d_all, augment=global], data: *real_split}
  3d_all_real_gt: {overrides: [*real_epochs, model=3d_all, augment=global, sampling=gt], data: *real_split}
  3d_all_sim: [model=3d_all]
  3d_all_ft: {overrides: [*real_epochs, optim.lr=1.0e-3, model=3d_all], data: *real_split, init: 3d_all_sim}
  3d_all_ft_gt: {overrides: [*real_epochs, optim.lr=1.0e-3, model=3d_all, augment=global, sampling=gt], data: *real_split,
                 init: 3d_all_sim}
evals:
  recipe:
    title: "3D_all, real keyframes 30-39 (top 40): real only or fine-tuned, by augmentation"
    runs: [3d_all_real, 3d_all_real_global, 3d_all_real_gt, 3d_all_ft, 3d_all_ft_gt]
    data: *real_split
    overrides: ["eval.layers=[32,16,8,4]", eval.topk=40]
compare:
  global_real_only:
    text: "augment=global helps real-only training (Car AP, with minus without)"
    a: [3d_all_real_global]
    b: [3d_all_real]
    layers: [32, 8]
    key: Car
  gt_real_only:
    text: "sampling=gt helps real-only training beside augment=global (Car AP, with minus without)"
    a: [3d_all_real_gt]
    b: [3d_all_real_global]
    layers: [32, 8]
    key: Car
  finetuned_beats_real_only:
    text: "fine-tuned from simulation beats real only (Car AP, fine-tuned minus real only; the paper's augmentation, and global + gt)"
    a: [3d_all_ft, 3d_all_ft_gt]
    b: [3d_all_real, 3d_all_real_gt]
    layers: [32, 8]
    key: Car
