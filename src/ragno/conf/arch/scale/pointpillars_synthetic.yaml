# @package _global_
# data=synthetic (the default) runs PointPillars at CPU scale unless scale=... says otherwise.
defaults:
  - pointpillars_cpu
