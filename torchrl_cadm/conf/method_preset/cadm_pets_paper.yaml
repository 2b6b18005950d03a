# @package _global_
# 20 particles over the 5 members
planner:
  particles: 20
