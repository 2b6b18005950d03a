# @package _global_
# the paper's lr 0.01 (1e-3 fits the LSTM far slower than the MLPs of the other methods in 40 epochs)
options:
  hidden_size: 64
  burn_in: 10
protocol:
  lr: 0.01
model:
  future_length: 50
