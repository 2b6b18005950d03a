defaults:
  - common
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled
  - _self_

method: rebal
# null: the preset's value (torchrl_cadm/methods/meta_rl.py REBAL_DEFAULTS); model.future_length is the
# training segment length T of protocol.batch_unit=segment (cpu / tiny); paper: batch_unit=episode (whole episodes)
options:
  hidden_size: null   # LSTM units; paper 256 (cpu 64)
  bptt_length: null   # truncated BPTT chunk; paper 100
  burn_in: null       # leading segment steps left out of the loss (segments start mid-episode from a zero state); paper 0
