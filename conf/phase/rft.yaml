# @package _global_
phase: rft
