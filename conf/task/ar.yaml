# @package _global_
task: ar
