"""Resumable training checkpoints with orbax.

A checkpoint holds everything a killed run needs to continue as if it had never stopped: the trainable
parameters (adapters, or every weight under full fine-tuning), the optimizer state, and a small JSON record of
the step, the data iterator's position and the PRNG key. Frozen base weights are never written here: they are
re-read from the model directory.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp


class Checkpointer:
  """An orbax CheckpointManager over {state: pytree, meta: json} items, one directory per phase."""

  def __init__(self, directory: str | Path, *, keep: int = 2, save_every: int = 0, asynchronous: bool = False):
    self.directory = Path(directory).absolute()
    # Synchronous by default: the state is small (adapters + their moments) and a kill right after `save`
    # returns must still find the checkpoint finalized.
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                           save_interval_steps=max(int(save_every), 1),
                                           enable_async_checkpointing=asynchronous)
    self._mgr = ocp.CheckpointManager(self.directory, options=options, item_names=("state", "meta"))

  def latest_step(self) -> int | None:
    return self._mgr.latest_step()

  def save(self, step: int, state: Any, meta: dict[str, Any], *, force: bool = False) -> bool:
    saved = self._mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                                          meta=ocp.args.JsonSave(meta)), force=force)
    return bool(saved)

  def restore(self, state_like: Any, step: int | None = None) -> tuple[Any, dict[str, Any]]:
    """Restore onto the structure, dtypes and shardings of `state_like` (a pytree of arrays)."""
    step = self.latest_step() if step is None else step
    if step is None:
      raise FileNotFoundError(f"no checkpoint under {self.directory}")
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, state_like)
    out = self._mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract),
                                                           meta=ocp.args.JsonRestore()))
    return out.state, dict(out.meta)

  def wait(self) -> None:
    self._mgr.wait_until_finished()

  def close(self) -> None:
    self._mgr.wait_until_finished()
    self._mgr.close()


def key_to_json(key: jax.Array) -> list[int]:
  return np.asarray(jax.random.key_data(key)).astype(np.uint32).tolist()


def key_from_json(data: list[int]) -> jax.Array:
  return jax.random.wrap_key_data(np.asarray(data, dtype=np.uint32))
