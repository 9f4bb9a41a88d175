# The training app's root config: `python -m endovla_jax.train +phase=sft|rft|dft [group=option ...]`.
# Schema (types, defaults, docs): endovla_jax/train/config.py.
defaults:
  - train_schema
  - model: tiny
  - data: sim
  - task: pp
  - prompt: mix
  - lora: default
  - optim: ${model}
  - rl: default
  - mesh: default
  - _self_

hydra:
  run:
    dir: runs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${phase}_${task}_${prompt}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.override_dirname}
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [seed, resume, init_from]
