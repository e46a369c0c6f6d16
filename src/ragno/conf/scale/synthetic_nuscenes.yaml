# @package _global_
# data=synthetic_nuscenes runs at CPU scale unless scale=... says otherwise (as data=synthetic).
defaults:
  - cpu
