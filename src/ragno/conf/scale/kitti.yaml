# @package _global_
# data=kitti trains at the paper's scale unless scale=... says otherwise.
defaults:
  - paper
