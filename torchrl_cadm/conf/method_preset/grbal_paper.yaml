# @package _global_
# learning_to_adapt's run_grbal.py: a meta-batch of 10 random 2M windows, N / (2M * 10) meta-steps per epoch, up to
# 100 epochs; M = K = 16; its 3x512 model and random-shooting planner (500 candidates, horizon 10)
protocol:
  batch_size: 10
  batch_unit: window
  epochs: 100
model:
  hidden: [512, 512, 512]
  history_length: 16
  future_length: 16
planner:
  type: rs
  num_candidates: 500
  horizon: 10
