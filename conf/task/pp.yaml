# @package _global_
task: pp
