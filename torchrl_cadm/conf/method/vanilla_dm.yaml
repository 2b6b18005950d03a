# @package _global_
method: vanilla_dm
