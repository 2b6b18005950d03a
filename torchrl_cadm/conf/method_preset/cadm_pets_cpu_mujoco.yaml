# @package _global_
# one particle per member
planner:
  particles: 5
