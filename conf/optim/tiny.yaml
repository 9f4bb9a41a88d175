# @package _global_
# The tiny preset trains from scratch on a CPU: a larger learning rate and batch, a short fixed schedule. Its
# processor feeds the model 224x224 frames (max_pixels), so its simulator data is rendered at 224x224 (3x less
# generation time than the paper's 400x400; labels, FR and boxes scale with the frame).
sft: {lr: 1.0e-3, schedule: cosine, warmup_steps: 20, batch_size: 16, epochs: 1.0, max_steps: 400, weight_decay: 0.01, trainable: full}
rft: {lr: 2.0e-4, schedule: constant, batch_size: 8, epochs: 1.0, max_steps: 60}
data: {frame_size: 224}
