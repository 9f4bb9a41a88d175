# @package _global_
# Paper section 5.1: SFT AdamW 2e-4, linear decay, batch 2, 1 epoch; RFT AdamW 1e-5, batch 4.
sft: {lr: 2.0e-4, schedule: linear, batch_size: 2, epochs: 1.0}
rft: {lr: 1.0e-5, schedule: constant, batch_size: 4, epochs: 1.0}
