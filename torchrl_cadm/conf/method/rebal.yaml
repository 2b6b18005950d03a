# @package _global_
# ReBAL (Nagabandi et al., ICLR 2019), its options at the paper's values (learning_to_adapt's run_rebal.py).
method: rebal
options:
  hidden_size: 256      # LSTM units
  bptt_length: 100      # truncated-BPTT chunk (steps)
  burn_in: 0            # leading steps of each training segment left out of the loss
