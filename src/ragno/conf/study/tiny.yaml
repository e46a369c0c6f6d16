# A seconds-long study with the same steps as paper_cpu (tests and trying the machinery):
# 6 small frames, width 8, one epoch, two models, two seeds.
name: tiny
data: [data=synthetic, data.frames=6, data.val_fraction=0.5, data.workers=1, data.sim.image_width=310,
       data.sim.image_height=94, data.sim.azimuth_res_deg=0.5, data.loader.num_workers=0]
train: [scale=cpu, net.width=8, trainer.max_epochs=1, trainer.enable_model_summary=false]
seeds: [0, 1]
transfer: {frames: 2, sensor: hdl32, seed: 1, val_fraction: 0.0, frames_per_scene: 2,
           sim: {surround_width: 320, surround_height: 180, azimuth_res_deg: 0.5},
           data: [data.loader.num_workers=0]}
runs:
  cam_few: [model=cam_few]
  3d_all: [model=3d_all]
evals:
  presets:
    title: "Two presets by number of test layers"
    runs: [3d_all, cam_few]
    overrides: ["eval.layers=[64,16]"]
  transfer:
    title: "Transfer to the nuScenes-format set"
    runs: [3d_all, cam_few]
    overrides: [eval.layers=null, eval.topk=40]
    transfer: true
real:            # the real-KITTI fit machinery on the real frames (one epoch of a narrow 3D_all)
  root: ${oc.env:RAGNO_REAL_DATA,null}
  subdir: kitti
  split: trainval
  train: [model=3d_all, scale=cpu, net.width=8, trainer.max_epochs=1, augment=none, data.loader.num_workers=0,
          trainer.enable_model_summary=false]
  eval: ["eval.layers=[64,16]"]
  predict: []
