# Shared schema of every recipe (torchrl_cadm.training.config.DEFAULTS mirrors it; a test keeps them equal).
# null inside protocol / model / planner means "the preset's value" (see docs/recipes.md); set any of them on the
# command line, e.g.  python recipes/cadm_pets.py task=cartpole preset=paper planner.candidates=500
task: pendulum          # cartpole | pendulum | halfcheetah | crippled_halfcheetah | ant | slim_humanoid | ...
method: ???             # set by each recipe's own config
seed: 0
device: cpu
preset: cpu             # paper | cpu | tiny
resume: null            # a run directory: continue it from its last checkpoint
run_dir: null           # default runs/<method>-<task>-<preset>-s<seed>-<time>
logger: csv             # csv | tensorboard | wandb | none
progress: true          # tqdm progress bar
threads: 1              # torch.set_num_threads (null: torch default); 1 is fastest for small models on a busy CPU

protocol:
  iterations: null              # including iteration 0 (random actions); paper 20
  episodes_per_iteration: null  # paper 10
  num_envs: null                # collection envs stepped together; paper 10
  random_first_iteration: null  # paper true
  epochs: null                  # paper 5 (GrBAL 100, ReBAL 50: learning_to_adapt)
  batch_size: null              # units (batch_unit) per member per step; paper 256 (CaDM, Stacked DM), 32 (Vanilla DM, PE-TS), 10 (GrBAL, ReBAL)
  batch_unit: null              # segment | sample | window (grbal) | episode (rebal); paper: as the original code
                                # (sample; grbal window; rebal episode), cpu / tiny: segment
  lr: null                      # Adam; paper 1e-3
  valid_fraction: null          # held-out episodes; paper 0.1
  eval_episodes_per_corner: null  # paper 10
  eval_every: null              # paper 1 (after every iteration)
  eval_regimes: null            # paper [train, moderate, extreme]
  eval_seed: null               # fixed: the same evaluation episodes after every iteration
  max_episode_steps: null       # null: the task's episode length
  fit_precision: null           # fp32 | bf16 | tf32 (CUDA): matmuls of the training steps; paper fp32

model:
  hidden: null            # paper [200, 200, 200, 200]
  encoder_hidden: null    # paper [256, 128, 64]
  context_dim: null       # paper 10
  history_length: null    # K; paper 10
  future_length: null     # M; paper 10
  beta: null              # backward-loss weight; paper 0.5
  ensemble_size: null     # the method's (5 for PE-TS)
  probabilistic: null     # the method's

planner:
  type: null              # auto | rs | cem (paper: rs for cartpole / pendulum, cem for MuJoCo)
  candidates: null        # paper 1000 (rs) / 200 (cem)
  horizon: null           # paper 30
  particles: null         # paper 20 for PE-TS methods, 1 otherwise
  elites: null            # cem; paper 50
  cem_iterations: null    # cem; paper 5
  alpha: null             # cem smoothing; paper 0.1
  compile: null           # true: torch.compile the imagined trajectory (speed only; each new shape compiles once)
  precision: null         # fp32 | bf16 | tf32 (CUDA): matmuls of the imagined steps; paper fp32

options: {}               # method-specific settings (a method's own config may fill this group)

hydra:
  run:
    dir: .
  sweep:
    dir: .
    subdir: .
  output_subdir: null
  job:
    chdir: false
