# @package _global_
# data=nuscenes trains at the paper's scale unless scale=... says otherwise.
defaults:
  - paper
