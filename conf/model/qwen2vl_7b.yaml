# Qwen2-VL-7B(-Instruct) from a local HF directory: model.path=/path/to/Qwen2-VL-7B-Instruct
name: qwen2vl_7b
path: ???
dtype: bfloat16
param_dtype: bfloat16
