# @package _global_
prompt: mix
