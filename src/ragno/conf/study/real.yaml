# The real study: R-AGNO-RPN and PointPillars on a real LiDAR (nuScenes scene-0523, HDL-32E, 40 keyframes x 6
# cameras), over seeds, at the CPU scale. Three ways to train each of six presets:
#   (a) zero-shot: trained on simulation only (data=synthetic_nuscenes: the HDL-32E and six cameras simulated),
#       scored on all 40 real keyframes;
#   (b) real only: trained on real keyframes 0-29, scored on keyframes 30-39;
#   (c) fine-tuned: (a)'s network of the same seed (init=), trained on keyframes 0-29, scored on 30-39.
#   RAGNO_REAL_DATA=../shared/data ragno study study=real out=studies/real report=docs/results/real_study
# (studies/real is committed without its checkpoints, so the study goes on across machines: docs/study.md)
name: real
scene: ${oc.env:RAGNO_REAL_DATA,../shared/data}/nuscenes-0523   # a folder holding nuscenes-0523/
# The simulated pretraining set (every run's data unless the run names its own).
data: [data=synthetic_nuscenes, data.frames=50, data.seed=0]
train: [scale=cpu, trainer.check_val_every_n_epoch=4]
seeds: [0, 1, 2]
transfer: null
# The real scene split inside itself by keyframe (ragno.data.nuscenes.KeyframeSelection).
real_split: &real_split [data=nuscenes, "data.root=${study.scene}", "data.splits.train=[scene-0523:0-29]",
                         "data.splits.val=[scene-0523:30-39]", data.loader.num_workers=2]
all_keyframes: &all_keyframes [data=nuscenes, "data.root=${study.scene}"]
# Real frames need 24 epochs where the simulated ones need 8 (docs/results/real.md, section 1: 3D_all fits the 240
# real samples to Car 45.6 % in 8 epochs, 90.4 % in 24); fine-tuning starts from the simulated network at a third
# of the CPU scale's peak learning rate (provisional: section 3).
real_epochs: &real_epochs trainer.max_epochs=24
finetune: &finetune optim.lr=1.0e-3
# Few real frames (study=real_recipe, docs/results/real.md section 3; 3D_all, n = 3: each holds): a global rotation and
# scaling, and for the LiDAR-only presets ground-truth sampling (pasted objects have no image content, so the
# image presets take augment=global alone: each preset the augmentations that are valid for it).
runs:  # each preset's fine-tuning right after its pretraining: a session that stops between them loses no weights it needs
  pp_all_sim: [model=pp_all]
  pp_all_ft: {overrides: [*real_epochs, *finetune, model=pp_all, augment=global, sampling=gt], data: *real_split, init: pp_all_sim}
  pp_all_real: {overrides: [*real_epochs, model=pp_all, augment=global, sampling=gt], data: *real_split}
  pp_few_sim: [model=pp_few]
  pp_few_ft: {overrides: [*real_epochs, *finetune, model=pp_few, augment=global, sampling=gt], data: *real_split, init: pp_few_sim}
  pp_few_real: {overrides: [*real_epochs, model=pp_few, augment=global, sampling=gt], data: *real_split}
  3d_all_sim: [model=3d_all]
  3d_all_ft: {overrides: [*real_epochs, *finetune, model=3d_all, augment=global, sampling=gt], data: *real_split, init: 3d_all_sim}
  3d_all_real: {overrides: [*real_epochs, model=3d_all, augment=global, sampling=gt], data: *real_split}
  3d_few_sim: [model=3d_few]
  3d_few_ft: {overrides: [*real_epochs, *finetune, model=3d_few, augment=global, sampling=gt], data: *real_split, init: 3d_few_sim}
  3d_few_real: {overrides: [*real_epochs, model=3d_few, augment=global, sampling=gt], data: *real_split}
  cam3d_few_sim: [model=cam3d_few]
  cam3d_few_ft: {overrides: [*real_epochs, *finetune, model=cam3d_few, augment=global], data: *real_split, init: cam3d_few_sim}
  cam3d_few_real: {overrides: [*real_epochs, model=cam3d_few, augment=global], data: *real_split}
  cam_few_sim: [model=cam_few]
  cam_few_ft: {overrides: [*real_epochs, *finetune, model=cam_few, augment=global], data: *real_split, init: cam_few_sim}
  cam_few_real: {overrides: [*real_epochs, model=cam_few, augment=global], data: *real_split}
evals:
  zero_shot:
    title: "(a) Zero-shot: trained on simulation only, all 40 real keyframes (top 40)"
    runs: [pp_all_sim, pp_few_sim, 3d_all_sim, 3d_few_sim, cam3d_few_sim, cam_few_sim]
    data: *all_keyframes
    overrides: ["eval.layers=[32,16,8,4]", eval.topk=40]
  real_only:
    title: "(b) Real only: trained on keyframes 0-29, scored on 30-39 (top 40)"
    runs: [pp_all_real, pp_few_real, 3d_all_real, 3d_few_real, cam3d_few_real, cam_few_real]
    data: *real_split
    overrides: ["eval.layers=[32,16,8,4]", eval.topk=40]
  fine_tuned:
    title: "(c) Simulation, then fine-tuned on keyframes 0-29, scored on 30-39 (top 40)"
    runs: [pp_all_ft, pp_few_ft, 3d_all_ft, 3d_few_ft, cam3d_few_ft, cam_few_ft]
    data: *real_split
    overrides: ["eval.layers=[32,16,8,4]", eval.topk=40]
# Findings judged over the seeds (paired by seed): a positive difference is what the text claims.
compare:
  few_beats_all_real:
    text: "_few beats _all on real LiDAR (fine-tuned; mAP, _few minus _all)"
    a: [pp_few_ft, 3d_few_ft]
    b: [pp_all_ft, 3d_all_ft]
    layers: [8]
  few_beats_all_real_only:
    text: "_few beats _all on real LiDAR (real only; mAP, _few minus _all)"
    a: [pp_few_real, 3d_few_real]
    b: [pp_all_real, 3d_all_real]
    layers: [8]
  finetuned_beats_real_only:
    text: "fine-tuned from simulation beats real only (Car AP, fine-tuned minus real only)"
    a: [pp_all_ft, pp_few_ft, 3d_all_ft, 3d_few_ft, cam3d_few_ft, cam_few_ft]
    b: [pp_all_real, pp_few_real, 3d_all_real, 3d_few_real, cam3d_few_real, cam_few_real]
    layers: [32, 8]
    key: Car
  ragno_beats_pointpillars:
    text: "R-AGNO-RPN beats PointPillars (fine-tuned; mAP, 3D_few / Cam_few minus PP_few)"
    a: [3d_few_ft, cam_few_ft]
    b: [pp_few_ft, pp_few_ft]
    layers: [32, 8]
