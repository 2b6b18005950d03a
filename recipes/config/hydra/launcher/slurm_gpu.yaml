# @package _global_
# SLURM, 1 GPU per run: MuJoCo tasks (halfcheetah, crippled_halfcheetah, ant, slim_humanoid, ...) at preset=paper.
# The planner and the model run on the GPU; the envs step on the CPU side with one torch thread. Add device=cuda:
#   python recipes/cadm_pets.py -m hydra/launcher=slurm_gpu hydra.launcher.partition=gpu device=cuda preset=paper \
#       task=halfcheetah,ant seed=0,1,2,3,4 resume=auto run_dir='runs/grid/cadm_pets-${task}-paper-s${seed}'
# Times are estimates (no GPU was available to this work): 1.5-5 GPU-hours per run from FLOP counts
# (docs/scaling.md). 8 h per job and up to 3 requeues (resume=auto continues from the last checkpoint) leave a
# margin; lower timeout_min once you have measured an iteration on your GPUs.
defaults:
  - /hydra/launcher/submitit_slurm@hydra.launcher
  - _self_

hydra:
  launcher:
    submitit_folder: runs/.submitit/%j
    timeout_min: 480
    max_num_timeout: 3
    signal_delay_s: 300  # an iteration's work since the last checkpoint is lost on requeue; signal early
    gpus_per_node: 1     # some clusters want gres: gpu:1 instead (hydra.launcher.gres=gpu:1)
    cpus_per_task: 4     # one torch thread for the model; the rest for MuJoCo stepping, CUDA and the python side
    tasks_per_node: 1
    mem_gb: 32           # 20 x 10 episodes x 1000 steps of replay plus the eval envs: well under this (estimated)
    nodes: 1
    array_parallelism: 64
    partition: null
    account: null
    setup:
      - export OMP_NUM_THREADS=1
      - export MKL_NUM_THREADS=1
  job:
    env_set:
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
