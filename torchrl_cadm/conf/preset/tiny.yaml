# @package _global_
# Seconds: for tests and smoke runs only. It evaluates the train and moderate regimes, not the extreme one.
preset: tiny
protocol:
  iterations: 2
  episodes_per_iteration: 1
  num_envs: 1
  epochs: 1
  batch_size: 16
  batch_unit: segment
  eval_episodes_per_corner: 1
  eval_regimes: [train, moderate]
  max_episode_steps: 20
model:
  hidden: [16, 16]
  encoder_hidden: [16]
  context_dim: 4
  history_length: 3
  future_length: 3
planner:
  num_candidates: 8
  horizon: 3
  elites: 4
  cem_iterations: 2
