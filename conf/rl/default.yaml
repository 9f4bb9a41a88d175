# GRPO as VLM-R1: G=4 at temperature 1 (no top-k), k3 KL with beta 0.04, clip 0.2, sequence-mean loss.
group_size: 4
temperature: 1.0
top_p: 1.0
top_k: 0
beta: 0.04
eps_low: 0.2
mu: 1
aggregation: grpo
advantage_scale: group
