# @package _global_
# a 5-member probabilistic ensemble (Gaussian NLL), planned with trajectory sampling
method: pets
model:
  ensemble_size: 5
  probabilistic: true
