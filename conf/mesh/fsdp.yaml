# Every device on the fsdp axis: batch rows and parameter / optimizer-state shards (7B on several GPUs).
data: 1
fsdp: -1
tensor: 1
distributed: null
