# @package _global_
task: general
