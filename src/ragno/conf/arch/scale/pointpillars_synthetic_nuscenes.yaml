# @package _global_
# data=synthetic_nuscenes runs PointPillars at CPU scale unless scale=... says otherwise.
defaults:
  - pointpillars_cpu
