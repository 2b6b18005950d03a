# @package _global_
options:
  hidden_size: 16
  burn_in: 1
