# @package _global_
# No training: evaluate the model as loaded (paper Table 1, the base model).
phase: base
