# The embedded default: a few-layer Qwen2-VL with a small tokenizer, random-initialised and trained from scratch.
name: tiny
dtype: float32
param_dtype: float32
# Three decoder layers: with the warmed-up vision tower (conf/optim/tiny.yaml) the decoder's read-out of the box is
# the limit, and a third layer lifts I_b IoU from 0.23 to 0.36 (session 8, one run each).
tiny_layers: 3
