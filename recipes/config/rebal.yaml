# recipes/rebal.py: every value is in torchrl_cadm/conf (model_based.yaml, preset/, method/rebal.yaml, method_preset/).
# Override any key on the command line, e.g.  python recipes/rebal.py task=cartpole preset=paper seed=3
defaults:
  - model_based
  - override method: rebal
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled
  - _self_

hydra:
  help:
    template: ${cadm.recipe_help:rebal}
  searchpath:
    - pkg://torchrl_cadm.conf
  run:
    dir: .
  sweep:
    dir: .
    subdir: .
  output_subdir: null
  job:
    chdir: false
