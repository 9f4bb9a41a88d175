# `python -m endovla_jax.evaluate checkpoint=<run dir> | policy=oracle|random|base [task=all|general] [episodes=1000] ...`
# Schema (types, defaults, docs): endovla_jax/evaluate.py (EvaluateConfig).
# task and prompt are the training app's config groups (conf/task, conf/prompt), shared.
defaults:
  - evaluate_schema
  - task: pp
  - prompt: ia
  - _self_

hydra:
  run:
    dir: runs/eval/${now:%Y-%m-%d}/${now:%H-%M-%S}_${policy}_${task}_${prompt}
  sweep:
    dir: multirun/eval/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
