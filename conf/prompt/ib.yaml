# @package _global_
prompt: ib
