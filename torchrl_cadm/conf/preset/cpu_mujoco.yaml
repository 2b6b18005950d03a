# @package _global_
# The CPU protocol for the 1000-step tasks (MuJoCo, dm_control): enough physics draws for the context to learn
# from, fits that stop at their held-out minimum, and one final evaluation large enough to resolve a gap. Each value
# and its reason: docs/recipes.md ("The cpu_mujoco protocol"); refused on cartpole / pendulum (use cpu there).
# Kept from the paper: the 4x200 model, the 256-128-64 encoder, K = M = 10, beta = 0.5, the parameter sets, whole
# episodes, each method's batches (256 one-step samples; 32 for Vanilla DM / PE-TS, method_preset/).
preset: cpu_mujoco
protocol:
  iterations: 10                   # iteration 0 (random actions) + 9 planned
  first_iteration_episodes: 10     # random episodes are nearly free: 10 physics draws, 1 held out from the first fit
  episodes_per_iteration: 4        # 10 + 9 x 4 = 46 episodes (46 physics draws) before the final evaluation
  num_envs: 4
  epochs: 5                        # the original's epochs per iteration, now a cap
  patience: 2                      # stop 2 epochs after the held-out minimum, keep its parameters
  batch_size: 256
  batch_unit: sample
  valid_fraction: 0.1
  eval_episodes_per_corner: 3      # 3 episodes per corner of train / moderate / extreme
  eval_iterations: []              # no intermediate evaluation: the collection returns are the learning curve
model:
  hidden: [200, 200, 200, 200]
  encoder_hidden: [256, 128, 64]
planner:
  type: cem
  num_candidates: 100
  horizon: 15
  elites: 20
  cem_iterations: 3
