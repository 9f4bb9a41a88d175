# @package _global_
prompt: id
