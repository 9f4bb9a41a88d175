# A dataset directory in the documented JSONL format (endovla_jax/data/dataset.py): data.path=/path/to/dataset
source: jsonl
path: ???
