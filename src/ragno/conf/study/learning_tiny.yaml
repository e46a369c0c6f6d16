# A seconds-long learning study with the machinery of study=learning (tests): two arms of a narrow
# 3D_all, one with two seeds, one epoch each on 6 small frames; the first's checkpoints also scored on
# another validation set.
name: learning_tiny
kind: learning
data: [data=synthetic, data.frames=6, data.val_fraction=0.5, data.workers=1, data.sim.image_width=310,
       data.sim.image_height=94, data.sim.azimuth_res_deg=0.5, data.loader.num_workers=0]
train: [scale=cpu, net.width=8, trainer.max_epochs=2, trainer.enable_model_summary=false]
seeds: [0, 1]
eval_layers: [64, 16]
arms:
  base: [model=3d_all]
  log: {overrides: [model=3d_all, net.size=log], seeds: [0]}
  # base's two checkpoints on another validation set (4 frames instead of 3): no trainings of its own
  base_val4:
    runs_of: base
    eval_data: [data=synthetic, data.frames=8, data.val_fraction=0.5, data.workers=1, data.sim.image_width=310,
                data.sim.image_height=94, data.sim.azimuth_res_deg=0.5, data.loader.num_workers=0]
questions:
  size:
    title: "Side code: linear vs log"
    arms: [base, log, base_val4]
curves: [base, log]
diagnose: [base]
