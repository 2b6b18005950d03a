# @package _global_
# The SLURM jobs as local processes (hydra-submitit-launcher's submitit_local): the same pickled jobs, logs and
# timeout / requeue handling as slurm_cpu, without a cluster. Every job of a sweep starts at once (there is no
# limit on parallel jobs locally): for many runs on one machine use joblib_cpu instead.
#   python recipes/vanilla_dm.py -m hydra/launcher=submitit_local_cpu task=pendulum seed=0,1 preset=tiny
# Job logs and pickles: runs/.submitit/<job id>/ (relative to where the command runs).
defaults:
  - /hydra/launcher/submitit_local@hydra.launcher
  - _self_

hydra:
  launcher:
    submitit_folder: runs/.submitit/%j
    timeout_min: 120     # preset=cpu: 1-21 min a run on a 2-core CPU (committed runs); cpu_mujoco 20-50; paper far longer
    cpus_per_task: 1
    gpus_per_node: 0
    tasks_per_node: 1
    mem_gb: 4
    nodes: 1
  job:
    env_set:
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
