# @package _global_
method: stacked_dm
