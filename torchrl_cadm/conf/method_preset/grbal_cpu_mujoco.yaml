# @package _global_
# learning_to_adapt's fit (a meta-batch of 10 random 2M windows, N / (2M * 10) meta-steps per epoch, up to 100
# epochs) under the shared stopping rule; M = K = 16 (paper); the inner lr of the cpu preset (docs/recipes.md); the
# shared 4x200 model and CEM planner (its 3x512 model plans at about 6x the cost)
protocol:
  batch_size: 10
  batch_unit: window
  epochs: 100
options:
  inner_lr: 0.03
model:
  history_length: 16
  future_length: 16
