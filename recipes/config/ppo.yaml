# PPO recipe (recipes/ppo.py): every value is in torchrl_cadm/conf/model_free/model_free.yaml.
defaults:
  - model_free
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled
  - _self_

hydra:
  help:
    template: ${cadm.recipe_help:ppo}
  searchpath:
    - pkg://torchrl_cadm.conf.model_free
  run:
    dir: .
  sweep:
    dir: .
    subdir: .
  output_subdir: null
  job:
    chdir: false
