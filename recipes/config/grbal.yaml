defaults:
  - common
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled
  - _self_

method: grbal
# null: the preset's value (torchrl_cadm/methods/meta_rl.py GRBAL_DEFAULTS); paper 1e-3, 1, false, relu
options:
  inner_lr: null      # adaptation SGD step size (cpu / tiny presets: 0.03)
  inner_steps: null   # SGD steps per adaptation
  first_order: null   # first-order MAML
  activation: null    # relu | tanh | swish
