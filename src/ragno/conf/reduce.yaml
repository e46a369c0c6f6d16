# ragno data reduce: one KITTI-layout copy of a split per number of laser layers, for any detector's own tools.
#   ragno data reduce data=kitti data.root=ROOT split=val layers=[32,16,8] out=DIR [trim=uniform] [copy=true]
# DIR/layers_L/training/velodyne/<id>.bin keeps the L evenly spaced layers that `ragno eval eval.layers=[L]` keeps,
# in the original point order and format; image_2, image_3, calib, label_2 and ImageSets are links (copy=true:
# copies of the split's files); DIR/layers_L/ragno_reduce.json lists every frame's kept layers and point counts.
# Resumable: a rerun skips the frames already written (each file is written under a temporary name, then renamed).
defaults:
  - data: kitti
  - trim: layers     # layers: the evenly spaced layers | uniform: the same share of points, chosen per frame id
  - override hydra/job_logging: stdout
  - override hydra/help: ragno
  - _self_

split: val           # a data.splits entry, any ImageSets name (trainval) or a split file
layers: [32, 16, 8]  # one copy per count (each in 1..data.num_layers)
out: ???             # the copies go to OUT/layers_L/
copy: false          # true: copy images, calibration, labels and ImageSets instead of linking them

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    name: reduce
    chdir: false
