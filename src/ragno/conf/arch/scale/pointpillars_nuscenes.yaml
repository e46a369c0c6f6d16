# @package _global_
# data=nuscenes trains PointPillars at the paper's scale unless scale=... says otherwise.
defaults:
  - pointpillars_paper
