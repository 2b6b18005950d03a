# @package _global_
# The paper's protocol: the values of model_based.yaml, unchanged.
preset: paper
