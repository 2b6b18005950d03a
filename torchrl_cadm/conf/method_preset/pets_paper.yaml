# @package _global_
# run_pets.py: batches of 32 one-step samples; 20 particles over the 5 members
protocol:
  batch_size: 32
planner:
  particles: 20
