# @package _global_
prompt: ia
