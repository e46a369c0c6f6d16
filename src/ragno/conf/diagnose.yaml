# ragno diagnose: what a trained heatmap network gets right and wrong, object by object.
#   ragno diagnose ckpt=RUN_DIR split=train              (the frames it trained on: can it fit them?)
#   ragno diagnose ckpt=RUN_DIR split=val frames=20 pictures=4   (proposals: green squares)
# Prints per class: own-class peaks, wrong-class peaks, recall of the top K at IoU 0.5, the (dx, dy, s)
# errors at the object cells, the heads' merge share per scale; with the training run's gradient
# norms per component (its metrics.csv). Writes diagnose.json and heatmaps/<frame>.png.
defaults:
  - data: synthetic
  - override hydra/help: ragno
  - _self_

ckpt: ???            # a checkpoint file, or a run directory (its checkpoints/last.ckpt)
split: train         # a data.splits entry (train: the frames the network was fitted to), or any ImageSets name / split file (KITTI format)
frames: null         # the first N frames of the split; null = all
top_k: null          # proposals per frame; null = the checkpoint's
near: 1              # output cells (Chebyshev) within which a peak or proposal counts as the object's
iou: 0.5
pictures: 4          # heatmaps/<frame>.png for the first N frames: target and predicted heatmaps with
                     # the ground-truth squares and the top-K proposals
device: auto
threads: auto
num_workers: 0
seed: 0

hydra:
  run:
    dir: outputs/diagnose/${now:%Y-%m-%d_%H-%M-%S}
  job:
    name: diagnose
    chdir: false
