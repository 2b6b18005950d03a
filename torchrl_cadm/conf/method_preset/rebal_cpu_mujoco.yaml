# @package _global_
# learning_to_adapt's fit (10 whole paths per update from a zero state, every step in the loss, up to 50 epochs,
# lr 0.01) under the shared stopping rule; a 128-unit LSTM (the paper's 256 plans at 2.8x a 4x200 MLP's cost,
# over the run budget); the shared CEM planner
protocol:
  batch_size: 10
  lr: 0.01
  batch_unit: episode
  epochs: 50
options:
  hidden_size: 128
model:
  future_length: 100
