# @package _global_
task: fruit
