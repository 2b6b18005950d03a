# @package _global_
# GrBAL (Nagabandi et al., ICLR 2019), its options at the paper's values (learning_to_adapt's run_grbal.py).
method: grbal
options:
  inner_lr: 1.0e-3      # SGD step size of the adaptation (meta-training and test time)
  inner_steps: 1        # SGD steps per adaptation
  first_order: false    # first-order MAML (no gradient through the inner step)
  activation: relu      # relu | tanh | swish
