# ragno eval: BEV AP at IoU 0.5 of trained models by number of test laser layers.
#   ragno eval ckpt=RUN_DIR/checkpoints/last.ckpt                        (synthetic val, 64 ... 8 layers)
#   ragno eval ckpt=PATH data=kitti data.root=ROOT eval.layers=[64,48,32,24,16,8]
#   ragno eval ckpt=[a.ckpt,b.ckpt] | ckpt=SWEEP_DIR                      (one table and figure comparing them)
#   ragno eval ckpt=PATH data=nuscenes data.root=ROOT eval.topk=40        (transfer; AP per camera too)
#   ragno eval results=[DIR_64,DIR_32,DIR_16,DIR_8] results_layers=[64,32,16,8] data=kitti data.root=ROOT
#                                            (any detector's KITTI-format result folders, one per layer count;
#                                             several detectors: results=[[A_64,...],[B_64,...]] results_names=[A,B])
# The network, its grid and classes come from each checkpoint; the data from this command.
defaults:
  - data: synthetic
  - override hydra/help: ragno
  - _self_

ckpt: null           # a checkpoint, a run or sweep directory, or a list [a,b,...] (this, results=, or both)
results: null        # KITTI-format result folders (one .txt per frame, label lines with a score): a folder, a list
                     # (one detector, one folder per results_layers entry) or a list of lists (several detectors)
results_layers: null # the test layer count of each detector's folders, in order (null: one folder, unaltered clouds)
results_names: null  # one name per detector (default: the parent folder's name of its first folder)
split: val           # a data.splits entry (train | val | test); KITTI-format data: any ImageSets name (trainval) or a split file
seed: 0
eval:
  layers: auto       # test layer counts: a list, an int, null (unaltered clouds), or auto = 64, 48, 32, 24, 16, 8
                     # scaled to the sensor (32 layers: 32, 24, 16, 12, 8, 4)
  trim: layers       # layers: keep N evenly spaced layers | uniform: keep the same share of points | none
  topk: null         # proposals per sample; null = the checkpoint's (20 on KITTI; the paper uses 40 on nuScenes)
  iou: 0.5
  interpolation: r40 # r40 (KITTI AP|R40) | r11 | r101 (COCO)
  gt_region: square  # square of side sqrt(w^2 + l^2) | tight (axis-aligned box of the rotated footprint)
  checkpoint: last   # which file of a run / sweep directory: last | best (by validation mAP)
  per_camera: auto   # also AP per camera: auto = on nuScenes
  batch_size: 1
  num_workers: ${data.loader.num_workers}
  device: auto       # auto (cuda if available) | cpu | cuda | cuda:N
  threads: auto      # CPU: torch intra-op threads; auto = the cores left by eval.num_workers; null = PyTorch's
  precision: "32"    # 32 | bf16 | 16 (autocast)
  channels_last: auto  # the networks' weights in channels-last memory format: true | false | auto (on the CPU; ragno.runtime.speed)
  compile: false     # torch.compile each network (dynamic shapes); the summary prints each one's compile time (ragno.runtime.speed)
  results_box: auto  # results= squares for the paper's measure: diagonal = sqrt(w^2 + l^2) (as the ground truth's) |
                     # side = w (ragno predict's squares) | auto = side for ragno predict's folders, else diagonal
  results_range: {x: [0.0, 50.0], y: [-25.0, 25.0]}  # results=, paper's measure: the search space (PAPER.md; every ragno
                     # model's grid): ground truth centred outside is ignored, detections centred outside are left out (counted)
  kitti: true        # results= and second-stage checkpoints (refine=) on KITTI-layout data: also the standard KITTI BEV
                     # and 3D AP on rotated boxes (IoU 0.7 Car, 0.5 Pedestrian / Cyclist; R40 and R11; easy / moderate /
                     # hard), ragno.evaluation.kitti_bev
  stage: final       # final = the network's output | rpn = a second-stage checkpoint's first-stage proposals (its RPN's
                     # squares, no boxes: what the stage starts from)
  nuscenes: true     # second-stage checkpoints on nuScenes data: also nuScenes' detection AP of the boxes (centre
                     # distance 0.5 / 1 / 2 / 4 m) and the errors mATE / mASE / mAOE, ragno.evaluation.nuscenes_det

hydra:
  run:
    dir: outputs/eval/${now:%Y-%m-%d_%H-%M-%S}
  job:
    name: eval
    chdir: false
