# @package _global_
# The tiny preset trains from scratch on a CPU: a larger learning rate and batch, a short fixed schedule.
sft: {lr: 1.0e-3, schedule: cosine, warmup_steps: 20, batch_size: 16, epochs: 1.0, max_steps: 400, weight_decay: 0.01, trainable: full}
rft: {lr: 2.0e-4, schedule: constant, batch_size: 8, epochs: 1.0, max_steps: 60}
