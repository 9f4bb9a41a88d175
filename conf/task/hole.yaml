# @package _global_
task: hole
