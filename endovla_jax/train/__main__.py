"""`python -m endovla_jax.train +phase=sft|rft|dft|base [overrides]` (Hydra; see conf/ and train/config.py)."""

from __future__ import annotations

import logging
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from endovla_jax.train import config as C

C.register()


@hydra.main(version_base="1.3", config_path="../../conf", config_name="config")
def main(cfg: DictConfig) -> None:
  from endovla_jax.sharding import initialize_distributed
  initialize_distributed(cfg.mesh.distributed)  # several hosts: before any other JAX use (README)
  from endovla_jax.train import pipeline  # deferred: jax import after Hydra parsed the CLI
  logging.getLogger("endovla_jax").setLevel(logging.INFO)
  for noisy in ("absl", "jax._src.xla_bridge", "matplotlib"):  # orbax logs every file it writes at INFO
    logging.getLogger(noisy).setLevel(logging.WARNING)
  if OmegaConf.is_missing(cfg, "phase"):
    raise SystemExit("no phase chosen: add +phase=sft (or rft, dft, base) to the command line")
  pipeline.run(C.to_dataclass(cfg), Path(HydraConfig.get().runtime.output_dir))


if __name__ == "__main__":
  main()
