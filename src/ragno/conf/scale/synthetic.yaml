# @package _global_
# data=synthetic (the default ragno train) runs at CPU scale unless scale=... says otherwise.
defaults:
  - cpu
