# Qwen2-VL-2B(-Instruct) from a local HF directory: model.path=/path/to/Qwen2-VL-2B-Instruct
name: qwen2vl_2b
path: ???
dtype: bfloat16
param_dtype: bfloat16
