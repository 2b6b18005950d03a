# @package _global_
# learning_to_adapt's run_rebal.py: 10 whole paths per update from a zero state, every step in the loss, up to 50
# epochs, lr 0.01; its random-shooting planner (500 candidates, horizon 10). model.future_length is the training
# segment of batch_unit "segment" (unused by "episode": whole episodes).
protocol:
  batch_size: 10
  lr: 0.01
  batch_unit: episode
  epochs: 50
model:
  future_length: 100
planner:
  type: rs
  num_candidates: 500
  horizon: 10
