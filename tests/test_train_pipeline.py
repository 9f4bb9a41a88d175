"""The training app end to end on a tiny model and a tiny JSONL dataset: determinism, kill + resume, exports,
eval.json, the reward-curve notebook, and a 2-run Hydra sweep collected into the paper's table."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from endovla_jax.train import pipeline
from endovla_jax.train.config import TrainConfig
from endovla_jax.train.run_dir import read_metrics

from conftest import run_killed_at_step, tiny_train_config

REPO = Path(__file__).resolve().parents[1]
TIMING_KEYS = {"samples_per_s", "tokens_per_s", "rollout_s", "step_s"}


def _cfg(dataset_dir: Path, phase: str = "sft", **kw) -> TrainConfig:
  return tiny_train_config(dataset_dir, phase, **kw)


def _comparable(rows):
  return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows]


def _adapter_tensors(run_dir: Path, phase: str = "sft") -> dict[str, np.ndarray]:
  from safetensors.numpy import load_file
  return load_file(str(run_dir / "adapters" / phase / "adapter_model.safetensors"))


@pytest.fixture
def sft_run(tiny_sft_run):
  return tiny_sft_run


@pytest.fixture
def dataset_dir(disc_dataset_dir):
  return disc_dataset_dir


def test_sft_run_writes_everything(sft_run):
  run_dir, result = sft_run
  for name in ("metrics.jsonl", "eval.json", "predictions.jsonl", "curves_sft.png", "adapters/sft/adapter_config.json"):
    assert (run_dir / name).exists(), name
  metrics = json.loads((run_dir / "eval.json").read_text())["metrics"]
  assert metrics["pp/ia/n"] == 4 and metrics["pp/ib/n"] == 4
  assert 0.0 <= metrics["pp/ib/iou"] <= 1.0
  rows = read_metrics(run_dir, "sft")
  assert [r["step"] for r in rows] == [1, 2, 3, 4]
  assert all(np.isfinite(r["loss"]) for r in rows)
  assert result["metrics"] == metrics


def test_same_seed_gives_identical_metrics(sft_run, dataset_dir, tmp_path):
  run_dir, _ = sft_run
  pipeline.run(dataclasses.replace(_cfg(dataset_dir), eval_at_end=False), tmp_path)
  assert _comparable(read_metrics(tmp_path, "sft")) == _comparable(read_metrics(run_dir, "sft"))
  a, b = _adapter_tensors(run_dir), _adapter_tensors(tmp_path)
  assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_killed_run_resumes_bit_identically(sft_run, dataset_dir, tmp_path, monkeypatch):
  run_dir, _ = sft_run
  cfg = dataclasses.replace(_cfg(dataset_dir), eval_at_end=False)
  run_killed_at_step(monkeypatch, lambda: pipeline.run(cfg, tmp_path), 3)  # step 3, after the step-2 save
  assert (tmp_path / "checkpoints" / "sft" / "2").exists()
  pipeline.run(dataclasses.replace(cfg, resume=True), tmp_path)
  a, b = _adapter_tensors(run_dir), _adapter_tensors(tmp_path)
  assert all(np.array_equal(a[k], b[k]) for k in a)
  # The resumed run logged steps 3 and 4 once more: the curve still has each step once, equal to the original.
  assert _comparable(read_metrics(tmp_path, "sft")) == _comparable(read_metrics(run_dir, "sft"))


def test_rft_from_sft_run(sft_run, dataset_dir, tmp_path):
  run_dir, _ = sft_run
  result = pipeline.run(_cfg(dataset_dir, phase="rft", init_from=str(run_dir)), tmp_path)
  rows = read_metrics(tmp_path, "rft")
  assert [r["step"] for r in rows] == [1, 2]
  for r in rows:
    assert 0.0 <= r["reward/total"] <= 3.0 and r["kl"] >= 0.0 and 1 <= r["completion_length"] <= 8
  assert (tmp_path / "adapters" / "rft" / "adapter_model.safetensors").exists()
  assert "pp/ia/pr" in result["metrics"]


def test_reward_curve_notebook_executes(sft_run, tmp_path):
  import nbformat
  from nbclient import NotebookClient
  run_dir, _ = sft_run
  nb = nbformat.read(str(REPO / "notebooks" / "reward_curves.ipynb"), as_version=4)
  os.environ["ENDOVLA_RUN_DIRS"] = str(run_dir)
  try:
    NotebookClient(nb, timeout=300, kernel_name="python3",
                   resources={"metadata": {"path": str(REPO / "notebooks")}}).execute()
  finally:
    del os.environ["ENDOVLA_RUN_DIRS"]
  outputs = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
  assert "rows" in outputs


def test_sweep_of_two_tiny_runs_produces_the_table(dataset_dir, tmp_path):
  env = dict(os.environ, PYTHONUNBUFFERED="1")
  cmd = [sys.executable, "-m", "endovla_jax.train", "-m", "--config-dir", str(REPO / "sweeps"),
         "+experiment=tiny_smoke", "data=jsonl", f"data.path={dataset_dir}", "sft.max_steps=1", "sft.batch_size=2",
         "vision_warmup.steps=1", "vision_warmup.batch_size=2",
         "eval_batch_size=8", "progress=false", f"hydra.sweep.dir={tmp_path / 'sweep'}"]
  subprocess.run(cmd, check=True, cwd=tmp_path, env=env, timeout=900)
  subprocess.run([sys.executable, "-m", "endovla_jax.train.collect", str(tmp_path / "sweep"), "--table", "table2"],
                 check=True, timeout=120)
  md = (tmp_path / "sweep" / "table2.md").read_text()
  sft_row = next(line for line in md.splitlines() if line.startswith("| SFT |"))
  cells = [c.strip() for c in sft_row.strip("|").split("|")]
  header = [c.strip() for c in md.splitlines()[0].strip("|").split("|")]
  filled = {h for h, c in zip(header, cells) if c != "-"}
  assert {"PP (IoU, I_b)", "PP (I_b)", "PP (I_a)"} <= filled
  assert (tmp_path / "sweep" / "table2.csv").exists()


def test_only_the_first_process_writes_metrics(tmp_path, monkeypatch):
  import jax
  from endovla_jax import sharding
  from endovla_jax.train.run_dir import MetricsWriter
  monkeypatch.setattr(jax, "process_index", lambda: 1)
  assert not sharding.is_primary()
  w = MetricsWriter(tmp_path / "second", enabled=sharding.is_primary())
  w.write("sft", 1, {"loss": 1.0})
  w.close()
  assert not (tmp_path / "second").exists()
  w = MetricsWriter(tmp_path / "first", tensorboard=False)
  w.write("sft", 1, {"loss": 1.0})
  w.close()
  assert (tmp_path / "first" / "metrics.jsonl").read_text().count("\n") == 1


def test_runs_table_averages_over_seeds(tmp_path):
  """`collect --table runs`: one row per sweep subdirectory; --average-over merges seeds into mean +- std."""
  import json
  import yaml
  from endovla_jax.train import collect
  for layers, seed, iou in ((2, 0, 0.10), (2, 1, 0.20), (4, 0, 0.30)):
    run = tmp_path / "sweep" / f"+phase=sft,model.tiny_layers={layers},model.tiny_seed={seed}"
    run.mkdir(parents=True)
    (run / "config.yaml").write_text(yaml.safe_dump({"phase": "sft"}))
    (run / "eval.json").write_text(json.dumps({"metrics": {"pp/ib/iou": iou, "pp/ib/pr": 0.5, "pp/ia/pr": 0.7}}))
  header, rows = collect.runs_table(collect.find_runs(tmp_path / "sweep"), tmp_path / "sweep", ("model.tiny_seed",))
  assert header == ["Run", "PP (IoU, I_b)", "PP (I_b)", "PP (I_a)", "runs"]
  by_name = {r[0]: r[1:] for r in rows}
  assert by_name["+phase=sft,model.tiny_layers=2"] == [f"15.0 +- {100 * 0.0707107:.1f}", "50.0 +- 0.0", "70.0 +- 0.0",
                                                       "2"]
  assert by_name["+phase=sft,model.tiny_layers=4"] == ["30.0", "50.0", "70.0", "1"]
  assert collect.main([str(tmp_path / "sweep"), "--table", "runs"]) == 0
  assert (tmp_path / "sweep" / "runs.md").read_text().count("\n") == 2 + 3


@pytest.mark.parametrize("sizes", [((400, 400),), ((400, 400), (280, 420))], ids=["stacked", "packed"])
def test_tower_feature_cache_gives_the_loss_of_the_pixels(tmp_path, sizes):
  """SFT on the cached tower features (merger + decoder only) computes the loss it computes from the pixels, for
  frames of one size (stacked patches) and of two (packed, zero-padded)."""
  from conftest import write_disc_dataset
  from endovla_jax.train import steps as S
  from endovla_jax.train.data import Batcher
  ds = write_disc_dataset(tmp_path / "ds", n_train=6, n_eval=2, sizes=sizes)
  ctx = pipeline.build(_cfg(ds), tmp_path / "run")
  model = pipeline.load_model(ctx)
  examples = pipeline.train_examples(ctx)
  batcher = Batcher(ctx.processor, model.cfg, examples)
  cache = pipeline.TowerFeatureCache(model.visual, batcher, chunk=4)  # 6 frames: a wrapped second chunk
  idx = np.array([5, 0, 7, 2])  # I_a and I_b rows of several frames
  pixels = batcher.batch(idx)
  features = cache.batch(batcher.batch(idx), examples)
  assert "pixel_values_np" not in features and features["vision_features_np"].ndim == pixels["pixel_values_np"].ndim
  keys = pipeline.DEVICE_KEYS + ("vision_features_np",)
  from_pixels, _ = S.sft_loss(model, pipeline.to_device(pixels))
  from_features, _ = S.sft_loss(model, pipeline.to_device(features, keys=keys))
  np.testing.assert_allclose(float(from_features), float(from_pixels), rtol=1e-5)


def test_prompt_repeats_weight_a_prompt_type(dataset_dir, tmp_path):
  from endovla_jax.train.config import PromptRepeatsConfig
  cfg = _cfg(dataset_dir)
  plain = pipeline.train_examples(pipeline.build(cfg, tmp_path / "a"))
  weighted_cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, prompt_repeats=PromptRepeatsConfig(ib=3)))
  weighted = pipeline.train_examples(pipeline.build(weighted_cfg, tmp_path / "b"))
  count = lambda ex, t: sum(e.prompt_type == t for e in ex)
  assert count(plain, "ia") == count(plain, "ib") == 12
  assert count(weighted, "ia") == 12 and count(weighted, "ib") == 36
  assert {(e.image_path, e.answer) for e in weighted} == {(e.image_path, e.answer) for e in plain}
  bad = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, prompt_repeats=PromptRepeatsConfig(ia=0)))
  with pytest.raises(ValueError, match="prompt_repeats.ia=0"):
    pipeline.train_examples(pipeline.build(bad, tmp_path / "c"))


def test_batchers_sharing_a_pixel_cache_decode_each_frame_once(dataset_dir, tmp_path, monkeypatch):
  from endovla_jax.train import data as data_mod
  ctx = pipeline.build(_cfg(dataset_dir), tmp_path)
  model_cfg = pipeline.load_model(ctx).cfg
  examples = pipeline.train_examples(ctx)  # every frame twice (I_a, I_b)
  reads = []
  real = data_mod.load_frame
  monkeypatch.setattr(data_mod, "load_frame", lambda path: reads.append(path) or real(path))
  first = data_mod.Batcher(ctx.processor, model_cfg, examples, pixel_cache=ctx.pixels)
  second = data_mod.Batcher(ctx.processor, model_cfg, examples, with_answer=False, pixel_cache=ctx.pixels)
  a = first.batch(np.arange(len(examples)))
  b = second.batch(np.arange(len(examples))[::-1])
  assert sorted(reads) == sorted({e.image_path for e in examples})
  np.testing.assert_array_equal(a["pixel_values_np"], b["pixel_values_np"][::-1])
