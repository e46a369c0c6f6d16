# The same study on the real datasets at the paper's scale (a GPU job): KITTI train / val for the
# trainings and the layer sweep, nuScenes (v1.0-mini, daylight scenes) for the transfer, everything
# else (runs, ablations, evaluations) as in paper_cpu:
#   ragno study study=paper study.kitti=/data/kitti study.nuscenes=/data/nuscenes out=study_paper report=study_paper/report
defaults:
  - paper_cpu
  - _self_

name: paper
kitti: ???       # KITTI root (training/, ImageSets/train.txt and val.txt)
nuscenes: ???    # nuScenes root (v1.0-mini/, samples/)
data: [data=kitti, "data.root=${study.kitti}"]
train: [scale=paper]   # 0.0625 m cells, width 64, 100 epochs (conf/scale/paper.yaml); seeds as paper_cpu's
transfer: {root: "${study.nuscenes}", data: []}
real: null                     # the study trains on real KITTI already
discussion: null
