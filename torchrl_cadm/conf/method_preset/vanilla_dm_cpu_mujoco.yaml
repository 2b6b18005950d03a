# @package _global_
# the original code (run_pets.py) fits Vanilla DM on one sample per transition in batches of 32
protocol:
  batch_size: 32
