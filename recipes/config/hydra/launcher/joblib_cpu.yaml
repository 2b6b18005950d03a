# @package _global_
# Parallel runs on one machine, CPU only (hydra-joblib-launcher; pip install -e ".[cluster]"): one process per
# run with one torch thread (the recipes' threads=1) and OMP_NUM_THREADS=1. For CartPole / Pendulum at any preset:
#   python recipes/cadm_pets.py -m hydra/launcher=joblib_cpu task=cartpole,pendulum seed=0,1,2
# n_jobs: runs side by side; -1 is one per CPU core. On a shared machine leave cores free:
# hydra.launcher.n_jobs=4.
defaults:
  - /hydra/launcher/joblib@hydra.launcher
  - _self_

hydra:
  launcher:
    n_jobs: -1
    backend: loky        # separate processes (each run has its own torch and env state)
    prefer: processes
    batch_size: 1        # one run per dispatch: long runs, so no batching
    pre_dispatch: n_jobs
  job:
    env_set:
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
