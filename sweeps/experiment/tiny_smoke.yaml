# @package _global_
# Two short tiny runs (SFT with I_a and I_b on PP): checks the sweep + collect machinery end to end.
hydra:
  sweeper:
    params:
      +phase: sft
      prompt: ia,ib
