# @package _global_
task: corl
