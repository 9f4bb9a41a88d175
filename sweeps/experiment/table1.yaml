# @package _global_
# Paper Table 1: motion prediction of the untrained base model, raw frames vs frames with the GT box drawn,
# I_a vs I_d, per task. Point model.path at a local Qwen2-VL checkpoint (the tiny random model gives chance).
#   python -m endovla_jax.train -m --config-dir sweeps +experiment=table1 model=qwen2vl_7b model.path=/ckpt/Qwen2-VL-7B-Instruct
#   python -m endovla_jax.train.collect multirun/<date>/<time> --table table1
hydra:
  sweeper:
    params:
      +phase: base
      data.draw_box: false,true
      prompt: ia,id
      task: pp,ar,cc
