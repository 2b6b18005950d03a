# @package _global_
options:
  inner_lr: 0.03
