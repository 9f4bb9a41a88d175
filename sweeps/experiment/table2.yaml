# @package _global_
# Paper Table 2: IoU (I_b) and action PR (I_a, I_b) for SFT / RFT / SFT+RFT, per task.
#   python -m endovla_jax.train -m --config-dir sweeps +experiment=table2
#   python -m endovla_jax.train.collect multirun/<date>/<time> --table table2
# Each run trains on one task and one prompt type and is evaluated on its held-out split.
hydra:
  sweeper:
    params:
      +phase: sft,rft,dft
      prompt: ia,ib
      task: pp,ar,cc
