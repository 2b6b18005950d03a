# @package _global_
# Parallel runs on one GPU machine (hydra-joblib-launcher): n_jobs runs share the GPU, each with one torch thread
# for its CPU side (the env stepping). Add device=cuda (and the preset) on the command line, e.g.
#   python recipes/cadm_pets.py -m hydra/launcher=joblib_gpu device=cuda preset=paper task=halfcheetah seed=0,1,2
# n_jobs=2 is a guess, not a measurement (no GPU was available to this work): raise it while nvidia-smi shows the
# GPU idle between plans and its memory allows (each run's planner holds a few GB at preset=paper, estimated).
defaults:
  - /hydra/launcher/joblib@hydra.launcher
  - _self_

hydra:
  launcher:
    n_jobs: 2
    backend: loky
    prefer: processes
    batch_size: 1
    pre_dispatch: n_jobs
  job:
    env_set:
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
