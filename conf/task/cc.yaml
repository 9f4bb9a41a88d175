# @package _global_
task: cc
