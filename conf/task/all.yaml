# @package _global_
task: all
