"""Test-session settings shared by every test file."""

import os
import shutil

from endovla_jax.xla_flags import set_mjx_cpu_flags  # noqa: E402

# MJX kinematics compile pathologically slowly on CPU with XLA's fusion emitters; set before jax starts.
set_mjx_cpu_flags()
if shutil.which("nvidia-smi") is None:
  os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", False)
# Reuse compiled executables across test runs on the same machine.
jax.config.update("jax_compilation_cache_dir", os.path.join(os.path.expanduser("~"), ".cache", "endovla_jax_xla"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


import numpy as np  # noqa: E402
import pytest  # noqa: E402


def write_disc_dataset(root, n_train: int = 12, n_eval: int = 4, seed: int = 0, sizes=((400, 400),)):
  """A tiny JSONL dataset: pink discs on a dark-red background, labelled with the paper's rules (a stand-in for
  simulator frames where a test needs a dataset but not the simulator). Frame i is sizes[i % len(sizes)] (h, w)."""
  import cv2
  from endovla_jax.data import dataset as D
  from endovla_jax.data.labels import action_for_box
  rng = np.random.default_rng(seed)
  (root / "frames").mkdir(parents=True)
  for split, n in (("train", n_train), ("eval", n_eval)):
    rows = []
    for i in range(n):
      h, w = sizes[i % len(sizes)]
      img = np.full((h, w, 3), (40, 20, 90), np.uint8)  # BGR
      r = int(rng.integers(20, 40))
      cx, cy = int(rng.integers(60, w - 60)), int(rng.integers(60, h - 60))
      cv2.circle(img, (cx, cy), r, (150, 120, 230), -1)
      name = f"frames/{split}_{i:03d}.png"
      cv2.imwrite(str(root / name), img)
      box = [cx - r, cy - r, 2 * r + 1, 2 * r + 1]
      rows.append(D.make_row(image=name, task="pp", bbox=box, action=action_for_box(box, (h, w)), width=w,
                             height=h, episode=f"{split}{i}"))
    D.write_jsonl(str(root / f"{split}.jsonl"), rows)
  return root


@pytest.fixture(scope="session")
def disc_dataset_dir(tmp_path_factory):
  return write_disc_dataset(tmp_path_factory.mktemp("disc_dataset"))


def tiny_train_config(dataset_dir, phase: str = "sft", **kw):
  """A few-step tiny-model TrainConfig on `dataset_dir` (LoRA SFT, so there are adapters to compare)."""
  import dataclasses
  from endovla_jax.train.config import DataConfig, ModelConfig, OptimConfig, RLConfig, TrainConfig
  base = TrainConfig(
      phase=phase, task="pp", prompt="mix", seed=0, log_every=1, checkpoint_every=2, eval_batch_size=8,
      progress=False, model=ModelConfig(name="tiny"), data=DataConfig(source="jsonl", path=str(dataset_dir)),
      sft=OptimConfig(lr=1e-3, schedule="cosine", batch_size=4, max_steps=4, trainable="lora"),
      rft=OptimConfig(lr=1e-4, schedule="constant", batch_size=2, max_steps=2),
      rl=RLConfig(max_new_tokens=8))
  return dataclasses.replace(base, **kw)


@pytest.fixture(scope="session")
def tiny_sft_run(disc_dataset_dir, tmp_path_factory):
  """(run dir, eval result) of a finished 4-step tiny SFT run, shared by the training and evaluation tests."""
  from endovla_jax.train import pipeline
  run_dir = tmp_path_factory.mktemp("sft_run")
  return run_dir, pipeline.run(tiny_train_config(disc_dataset_dir), run_dir)


def run_killed_at_step(monkeypatch, run, kill_at: int) -> None:
  """Calls `run()` with every jitted update step (`train.steps.make_update_step`) raising KeyboardInterrupt on its
  `kill_at`-th call, i.e. a run killed during that step of its first phase; expects the interrupt."""
  from endovla_jax.train import steps as S
  real = S.make_update_step

  def dying_update_step(*args, **kwargs):
    step = real(*args, **kwargs)
    calls = []

    def wrapped(*a):
      calls.append(1)
      if len(calls) == kill_at:
        raise KeyboardInterrupt("simulated kill")
      return step(*a)
    return wrapped

  monkeypatch.setattr(S, "make_update_step", dying_update_step)
  with pytest.raises(KeyboardInterrupt):
    run()
  monkeypatch.setattr(S, "make_update_step", real)
