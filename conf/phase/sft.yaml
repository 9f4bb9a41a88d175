# @package _global_
phase: sft
