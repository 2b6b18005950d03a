# @package _global_
method: oracle_dm
