# recipes/cadm_pets.py: every value is in torchrl_cadm/conf (model_based.yaml, preset/, method/cadm_pets.yaml, method_preset/).
# Override any key on the command line, e.g.  python recipes/cadm_pets.py task=cartpole preset=paper seed=3
defaults:
  - model_based
  - override method: cadm_pets
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled
  - _self_

hydra:
  help:
    template: ${cadm.recipe_help:cadm_pets}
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
