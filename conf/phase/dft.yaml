# @package _global_
phase: dft
