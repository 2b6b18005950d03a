defaults:
  - common
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled
  - _self_

method: oracle_dm
