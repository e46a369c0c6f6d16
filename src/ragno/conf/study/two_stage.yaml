# The second stage against a standard detector (docs/results/two_stage.md): PP_rot (the standard PointPillars
# with yaw, model=pp_rot) and the refined 3D_all, 3D_few, Cam3D_few and Cam_few (refine=points, trained jointly
# with their RPN), on the default simulated KITTI data at the CPU scale, over three seeds. Scored by KITTI's own
# measure (BEV and 3D AP|R40, moderate, rotated boxes, IoU 0.7 Car / 0.5 Pedestrian and Cyclist) at 64, 32, 16
# and 8 test layers; the refined boxes' squares against their own RPN's (eval.stage=rpn) by the paper's measure;
# and, zero-shot, nuScenes' detection measure of the boxes on the real scene-0523 (40 keyframes).
#   RAGNO_REAL_DATA=../shared/data ragno study study=two_stage out=studies/two_stage report=docs/results/two_stage_study
name: two_stage
scene: ${oc.env:RAGNO_REAL_DATA,../shared/data}/nuscenes-0523   # a folder holding nuscenes-0523/
data: [data=synthetic]
train: [scale=cpu, trainer.check_val_every_n_epoch=4]
seeds: [0, 1, 2]
transfer: null
runs:
  pp_rot: [model=pp_rot]
  3d_all_ref: [model=3d_all, refine=points]
  3d_few_ref: [model=3d_few, refine=points]
  cam3d_few_ref: [model=cam3d_few, refine=points]
  cam_few_ref: [model=cam_few, refine=points]
evals:
  kitti3d:
    title: "KITTI 3D AP|R40 (moderate) by test layers: PP_rot and the refined presets"
    runs: [pp_rot, 3d_all_ref, 3d_few_ref, cam3d_few_ref, cam_few_ref]
    overrides: ["eval.layers=[64,32,16,8]"]
    measure: kitti3d
  kitti_bev:
    title: "KITTI BEV AP|R40 (moderate) by test layers"
    runs: [pp_rot, 3d_all_ref, 3d_few_ref, cam3d_few_ref, cam_few_ref]
    overrides: ["eval.layers=[64,32,16,8]"]
    measure: kitti
  squares:
    title: "The paper's measure of the refined boxes' squares (side = the box's diagonal)"
    runs: [pp_rot, 3d_all_ref, 3d_few_ref, cam3d_few_ref, cam_few_ref]
    overrides: ["eval.layers=[64,32,16,8]"]
  first_stage:
    title: "The paper's measure of the same checkpoints' first-stage proposals (eval.stage=rpn)"
    runs: [3d_all_ref, 3d_few_ref, cam3d_few_ref, cam_few_ref]
    overrides: ["eval.layers=[64,32,16,8]", eval.stage=rpn]
  real_scene:
    title: "Zero-shot on the real nuScenes scene-0523 (40 keyframes, top 40): nuScenes' detection AP of the boxes"
    runs: [pp_rot, 3d_all_ref, 3d_few_ref, cam3d_few_ref, cam_few_ref]
    data: [data=nuscenes, "data.root=${study.scene}"]
    overrides: ["eval.layers=[32,16,8,4]", eval.topk=40]
    measure: nuscenes
compare:
  refined_vs_pp_rot:
    text: "a refined preset beats PP_rot (Car 3D AP|R40 moderate, refined minus PP_rot)"
    eval: kitti3d
    a: [3d_all_ref, 3d_few_ref, cam3d_few_ref, cam_few_ref]
    b: [pp_rot, pp_rot, pp_rot, pp_rot]
    layers: [64, 8]
    key: Car
  boxes_keep_the_objects:
    text: "the refined boxes' squares score at least their RPN's proposals (mAP, BEV AP at IoU 0.5, refined minus RPN)"
    a: [3d_all_ref, 3d_few_ref, cam3d_few_ref, cam_few_ref]
    b: [3d_all_ref, 3d_few_ref, cam3d_few_ref, cam_few_ref]
    b_eval: first_stage
    eval: squares
    layers: [64, 8]
    key: mAP
