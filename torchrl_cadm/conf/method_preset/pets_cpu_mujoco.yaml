# @package _global_
# run_pets.py: batches of 32 one-step samples; one particle per member (the cpu planner's budget)
protocol:
  batch_size: 32
planner:
  particles: 5
