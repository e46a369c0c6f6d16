# @package _global_
# A scaled-down model, grid and recipe for CPU runs, the same code and components as the paper's
# scale: 0.125 m cells (400 x 400 input, 100 x 100 output cells of 0.5 m), width 16, images at half
# resolution, 8 epochs. Decisions (measured in docs/results/learning.md, `ragno study study=learning`):
# - whole frames instead of the paper's 256 x 256 label crops (label_crop=false: the crop's narrow
#   frustum leaves a step a few objects, which 8 epochs cannot make up for); flip and jitter stay;
# - images at half resolution (backbone.input_scale=0.5), as the grid is half the paper's: whole
#   frames at full resolution would triple the image branch's time;
# - one-cycle max lr 3e-3 with a short warm-up (optim.pct_start=0.1 instead of 0.3: nothing learned in
#   the first 2.4 epochs) and the gradient norm clipped at 10 (trainer.gradient_clip_val; the first steps'
#   norms reach ~90 and the validation loss spiked at the one-cycle peak without it);
# - the side regressed as log s (net.size=log; one relative scale for 1 m pedestrians and 4 m cars);
# - the classification head starting at score 0.1 (net.prior=0.1, CenterPoint's bias -2.19) instead of
#   RetinaNet's 0.01, measured over 3 seeds per preset (mAP, 64 layers; 0.01 -> 0.1): 3D_all 50.9 ± 2.0 ->
#   60.3 ± 2.8, Cam3D_few 51.9 ± 2.1 -> 53.5 ± 1.2, 3D_few 47.3 ± 2.1 -> 49.2 ± 5.3, Cam_few 49.0 ± 1.5 ->
#   49.2 ± 0.6, Cam_all 48.5 ± 0.8 -> 54.7 ± 1.0: never lower, far higher for 3D_all and Cam_all. The paper scale keeps 0.01 (train.yaml): not measured there.
# PointPillars keeps its own CPU recipe (conf/arch/scale/pointpillars_cpu.yaml).
# These were chosen on the legacy initialisation; the fix that study found (variance-preserving FPN top-down
# convolutions, a regression head starting at (0, 0, 2 m): net.init, conf/train.yaml) is every scale's.
# Taken back one at a time on the fixed initialisation (3D_all, one seed each, against 50.9 ± 2.0 over 3 seeds):
# label crops 38.9 (Cyclist 3.1), peak lr 1e-3 40.8, no clipping 46.0: still needed; a 30 % warm-up 52.6,
# inside the noise: no longer needed, kept at 0.1 because every 3-seed result of the study used it.
# The seed spread (docs/results/learning.md, "The seed spread"): 3D_all's 2.8 points over 3 seeds is not the
# 50-frame validation set's (3.1 on 250 frames) and not helped by an EMA of the weights (ema=0.99); 12 epochs
# bring it to 0.8 but Cam_few's from 0.6 to 2.4 and Cam3D_few's from 1.1 to 2.05 (means +2.6, +3.1, +6.4):
# 8 epochs stay (1.5x less time); trainer.max_epochs=12 is the measured option.
label_crop: false
voxel:
  cell: 0.125
net:
  width: 16
  size: log
  prior: 0.1
backbone:
  input_scale: 0.5
optim:
  lr: 3.0e-3
  pct_start: 0.1
trainer:
  max_epochs: 8
  gradient_clip_val: 10
