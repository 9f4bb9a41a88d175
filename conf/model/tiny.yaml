# The embedded default: a few-layer Qwen2-VL with a small tokenizer, random-initialised and trained from scratch.
name: tiny
dtype: float32
param_dtype: float32
