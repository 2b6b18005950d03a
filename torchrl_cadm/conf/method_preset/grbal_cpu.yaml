# @package _global_
# inner lr 1e-3 barely moves a 3x64 model's predictions on Pendulum; 0.03 adapts visibly (docs/recipes.md)
options:
  inner_lr: 0.03
model:
  history_length: 16
  future_length: 16
