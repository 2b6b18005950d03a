# @package _global_
# SLURM, CPU only: one job per run, 1 core, one torch thread (hydra-submitit-launcher's submitit_slurm).
# For CartPole / Pendulum at any preset; set the partition / account of your cluster on the command line:
#   python recipes/cadm_vanilla.py -m hydra/launcher=slurm_cpu hydra.launcher.partition=cpu \
#       task=cartpole,pendulum seed=0,1,2,3,4 preset=paper resume=auto \
#       run_dir='runs/grid/cadm_vanilla-${task}-paper-s${seed}'
# Requeue: a job that reaches timeout_min is requeued with the same command line up to max_num_timeout times
# (preemptions are requeued too); with resume=auto it continues from its last checkpoint (docs/scaling.md).
# Keep hydra's process alive (it waits for the jobs), e.g. inside tmux / screen on the login node.
defaults:
  - /hydra/launcher/submitit_slurm@hydra.launcher
  - _self_

hydra:
  launcher:
    submitit_folder: runs/.submitit/%j
    # preset=cpu: 1-21 min per run (the committed runs: 71-1243 s, 2-core CPU); cpu_mujoco: about 20-50 min
    # (docs/recipes.md); preset=paper on Pendulum: 5-7 h (estimated from measured planner calls): 8 h, and up to 3
    # requeues, cover them with a margin
    timeout_min: 480
    max_num_timeout: 3
    signal_delay_s: 120  # USR2 this long before the time limit: submitit requeues the job
    cpus_per_task: 1
    gpus_per_node: null
    tasks_per_node: 1
    mem_gb: 4
    nodes: 1
    array_parallelism: 256
    partition: null
    account: null
    setup:
      - export OMP_NUM_THREADS=1
      - export MKL_NUM_THREADS=1
  job:
    env_set:
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
