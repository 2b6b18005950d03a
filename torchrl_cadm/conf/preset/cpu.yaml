# @package _global_
# A scaled-down protocol for a 2-core CPU. On the classic tasks: small networks, more epochs over the small data.
# On the 1000-step tasks (the second value of each ${cadm.per_task:...}): one run of Vanilla DM, Vanilla + CaDM or
# the oracle in about 40 minutes of one core of the slow AVX2 machines (12-21 min measured on HalfCheetah, two runs
# side by side; docs/recipes.md), keeping what the paper's claim rests on (the 4x200 model, the 256-128-64 encoder,
# K = M = 10, beta = 0.5, the parameter sets, whole episodes) and scaling the data, the fit, the planner and the
# evaluation (1 episode per corner after iterations 0, 2 and 4).
preset: cpu
protocol:
  iterations: ${cadm.per_task:6,5}
  episodes_per_iteration: ${cadm.per_task:4,2}
  num_envs: ${cadm.per_task:4,2}
  epochs: ${cadm.per_task:40,20}
  batch_size: 64
  batch_unit: segment
  eval_episodes_per_corner: ${cadm.per_task:5,1}
  eval_every: ${cadm.per_task:1,2}
model:
  hidden: ${cadm.per_task:[64,64,64],[200,200,200,200]}
  encoder_hidden: ${cadm.per_task:[64,32],[256,128,64]}
planner:
  num_candidates: 100
  horizon: 15
  elites: 20
  cem_iterations: 3
