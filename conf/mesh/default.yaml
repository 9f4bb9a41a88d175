# Every device on the data axis (pure data parallelism); schema and rules: endovla_jax/sharding.py (MeshConfig).
# Several GPUs: `mesh.fsdp=4` (weights + optimizer state split 4 ways, data = the rest), `mesh.tensor=2`, ...
data: -1
fsdp: 1
tensor: 1
distributed: null  # jax.distributed.initialize(): null = when the environment describes several processes
