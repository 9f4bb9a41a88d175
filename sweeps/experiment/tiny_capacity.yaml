# @package _global_
# The tiny preset's capacity x init-seed grid on the main job's data (PP, I_a + I_b): is a deeper or wider
# decoder worth its step cost, beyond the spread between random inits? (The default is 3 layers, conf/model/tiny.yaml;
# on 2 CPU cores one run takes ~8-12 min; measured single runs differed by as much as the effects, hence the seeds.)
#   python -m endovla_jax.train -m --config-dir sweeps +experiment=tiny_capacity
#   python -m endovla_jax.train.collect multirun/<date>/<time> --table runs --average-over model.tiny_seed
hydra:
  sweeper:
    params:
      +phase: sft
      model.tiny_layers: 2,3,4
      model.tiny_seed: 0,1,2
