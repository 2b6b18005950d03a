# @package _global_
method: cadm_vanilla
