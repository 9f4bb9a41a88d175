# @package _global_
# Paper Table 4: zero-shot general scenes (CORL letters + icon, fruit sequence, hole), SR per target within the FR and
# for the full sequence, for SFT / RFT / SFT+RFT checkpoints (training runs on PP/AR/CC), with and without the
# failsafe. An evaluation sweep: pass the three training run directories as a comma-separated list.
#   python -m endovla_jax.evaluate -m --config-dir sweeps +experiment=table4 checkpoint=<sft_run>,<rft_run>,<dft_run>
#   python -m endovla_jax.train.collect multirun/<date>/<time> --table table4
# Rows come from each checkpoint's own config.yaml (phase); 10 episodes of 200 steps per task, as the paper.
prompt: ib
offline: false
baselines: []
hydra:
  sweeper:
    params:
      task: corl,fruit,hole
      failsafe.enabled: true,false
