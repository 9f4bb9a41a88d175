"""The training pipeline behind `python -m endovla_jax.train`: model and data set-up, the SFT and GRPO loops,
checkpoint/resume, exports and the end-of-run evaluation.

Phases:
  sft   cross-entropy on answer tokens; LoRA adapters (paper) or every weight (`sft.trainable=full`, the tiny
        preset, which has no pretrained weights to adapt)
  rft   GRPO from `init_from=<sft run dir>` (or from the base model): G samples per prompt at temperature 1,
        on-device rewards, group-normalised advantages, clipped surrogate + k3 KL to the adapters-off reference
  dft   sft, then rft from its result, in one run directory
  base  no training: evaluate the model as loaded (paper Table 1)
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from endovla_jax import sharding
from endovla_jax.sharding import is_primary
from endovla_jax.data import dataset as D
from endovla_jax.data.augment import AUGMENT_MODES, flip_augment
from endovla_jax.eval.offline import Prediction, offline_metrics
from endovla_jax.model import lora as L
from endovla_jax.model.hf_io import load_pretrained, save_pretrained
from endovla_jax.model.processor import Processor
from endovla_jax.model.sampling import Sampler, SamplingConfig, grammar_constraint
from endovla_jax.rl import grpo
from endovla_jax.rl.grammar import build_grammar
from endovla_jax.rl.rewards import RewardWeights, build_parser_tables, compute_rewards, parse_tokens
from endovla_jax.sim.render import RENDER_VERSION
from endovla_jax.train import grounding as G
from endovla_jax.train import steps as S
from endovla_jax.train.checkpoint import Checkpointer, key_from_json, key_to_json
from endovla_jax.train.config import OptimConfig, TrainConfig, load_options
from endovla_jax.train.data import (Batcher, EpochIterator, IteratorState, PixelCache, TrainExample, make_examples,
                                    prefetch, prompt_types)
from endovla_jax.train.run_dir import MetricsWriter, write_provenance

log = logging.getLogger("endovla_jax.train")
TASK_SETS = {"pp": ("pp",), "ar": ("ar",), "cc": ("cc",), "all": ("pp", "ar", "cc")}
PREFETCH_WORKERS = min(8, os.cpu_count() or 1)
DEVICE_KEYS = ("input_ids_bt", "attention_mask_bt", "position_ids_3bt", "pixel_values_np", "image_pos_hw_n2",
               "image_segment_n", "loss_mask_bt", "target_pos_bk", "target_mask_bk")


@dataclasses.dataclass
class Context:
  cfg: TrainConfig
  run_dir: Path
  model_dir: Path
  processor: Processor
  train: D.Split
  eval: D.Split
  metrics: MetricsWriter
  plan: sharding.ShardingPlan   # the device mesh and rules: weights, optimizer state, batches, activations
  pixels: PixelCache            # decoded frames, shared by the run's batchers (data.cache_gb)


# ----------------------------------------------------------------------------------------------------------------
# Set-up
# ----------------------------------------------------------------------------------------------------------------

def resolve_model_dir(cfg: TrainConfig) -> Path:
  if cfg.model.name == "tiny" and not cfg.model.path:
    from endovla_jax.model.tiny import ensure_tiny_checkpoint
    cache = Path(os.path.expanduser("~/.cache/endovla_jax/models"))
    return ensure_tiny_checkpoint(cache, seed=cfg.model.tiny_seed, num_layers=cfg.model.tiny_layers)
  if not cfg.model.path:
    raise ValueError(f"model={cfg.model.name} needs model.path=<local HF checkpoint directory>")
  path = Path(cfg.model.path).expanduser()
  if not (path / "config.json").exists():
    raise FileNotFoundError(f"model.path={path}: no config.json (expected a local Hugging Face checkpoint dir)")
  return path


def resolve_dataset_dir(cfg: TrainConfig, tasks: tuple[str, ...]) -> Path:
  """The JSONL dataset directory; for `data.source=sim` generate it once (cached by its generator settings)."""
  d = cfg.data
  if d.source == "jsonl":
    if not d.path:
      raise ValueError("data=jsonl needs data.path=<dataset directory>")
    return Path(d.path).expanduser()
  if d.source != "sim":
    raise ValueError(f"data.source={d.source!r}: expected 'sim' or 'jsonl'")
  name = f"sim-r{RENDER_VERSION}-{d.size}-s{d.seed}-{d.frame_size}px-{'-'.join(tasks)}"
  out = Path(d.path).expanduser() if d.path else Path(d.cache_dir).expanduser() / name
  if not (out / "train.jsonl").exists():
    # A subprocess: the generator sets the XLA CPU flags MJX needs before jax is imported, without slowing
    # the training computations of this process.
    cmd = [sys.executable, "-m", "endovla_jax.data.generate", f"size={d.size}", f"seed={d.seed}",
           f"frame_size={d.frame_size}", f"out_dir={out}", f"tasks=[{','.join(tasks)}]"]
    log.info("generating the simulator dataset: %s", " ".join(cmd))
    subprocess.run(cmd, check=True)
  return out


def build(cfg: TrainConfig, run_dir: Path) -> Context:
  model_dir = resolve_model_dir(cfg)
  processor = Processor.from_dir(model_dir, max_pixels=cfg.model.max_pixels)
  tasks = TASK_SETS[cfg.task] if cfg.task in TASK_SETS else _bad("task", cfg.task, TASK_SETS)
  if cfg.data.augment not in AUGMENT_MODES:
    _bad("data.augment", cfg.data.augment, AUGMENT_MODES)
  data_dir = resolve_dataset_dir(cfg, tasks)
  splits = {}
  for split in D.SPLITS:
    s = D.load_split(str(data_dir), split, tasks=tasks, skip_invalid=cfg.data.skip_invalid)
    if s.skipped:
      log.warning("%s/%s.jsonl: skipped %d invalid rows (data.skip_invalid=true), e.g. %s", data_dir, split,
                  len(s.skipped), s.skipped[0])
    limit = cfg.data.max_train_examples if split == "train" else cfg.data.max_eval_examples
    if limit is not None:
      s = dataclasses.replace(s, samples=s.samples[:limit])
    splits[split] = s
  log.info("dataset %s: %d train / %d eval frames for task=%s", data_dir, len(splits["train"]),
           len(splits["eval"]), cfg.task)
  plan = sharding.plan_from_config(cfg.mesh)
  log.info("mesh %s over %d devices (%d processes)", dict(plan.mesh.shape), plan.mesh.size, jax.process_count())
  return Context(cfg, run_dir, model_dir, processor, splits["train"], splits["eval"],
                 MetricsWriter(run_dir, enabled=is_primary()), plan, PixelCache(_cache_bytes(cfg)))


def _bad(field: str, value: Any, allowed) -> Any:
  raise ValueError(f"{field}={value!r}: expected one of {sorted(allowed)}")


def load_model(ctx: Context):
  model, _ = load_pretrained(str(ctx.model_dir), **load_options(ctx.cfg.model))
  return model


def lora_config(cfg: TrainConfig) -> L.LoRAConfig:
  return L.LoRAConfig(rank=cfg.lora.rank, alpha=cfg.lora.alpha, dropout=cfg.lora.dropout,
                      target_regex=cfg.lora.targets or L.LLM_LINEARS, train_merger=cfg.lora.train_merger)


def has_lora(model) -> bool:
  return bool(jax.tree.leaves(nnx.state(model, nnx.LoRAParam)))


# ----------------------------------------------------------------------------------------------------------------
# Shared loop machinery
# ----------------------------------------------------------------------------------------------------------------

def total_steps(opt: OptimConfig, n_examples: int) -> int:
  if opt.max_steps is not None:
    return int(opt.max_steps)
  return max(1, math.ceil(opt.epochs * (n_examples // opt.batch_size)))


def train_examples(ctx: Context) -> list[TrainExample]:
  """The training split's examples (frames x prompt types), plus mirrored frames with `data.augment=flips`, each
  prompt type's examples `data.prompt_repeats[type]` times (in order: an epoch's permutation mixes them)."""
  cfg = ctx.cfg
  pairs = [(s, "") for s in ctx.train.samples]
  if cfg.data.augment == "flips":
    extra = flip_augment(ctx.train.samples)
    log.info("%s", extra.summary(len(ctx.train.samples)))
    pairs += extra.pairs
  examples = make_examples([s for s, _ in pairs], cfg.prompt, draw_box=cfg.data.draw_box,
                           target_names=cfg.target_names, paper_wording=cfg.paper_wording,
                           flips=[f for _, f in pairs])
  repeats = dataclasses.asdict(cfg.data.prompt_repeats)
  for name, n in repeats.items():
    if n < 1:
      raise ValueError(f"data.prompt_repeats.{name}={n}: expected a whole number >= 1")
  if any(repeats[t] > 1 for t in prompt_types(cfg.prompt)):
    examples = [e for e in examples for _ in range(repeats[e.prompt_type])]
    log.info("data.prompt_repeats %s: %d training examples per epoch", repeats, len(examples))
  return examples


def _cache_bytes(cfg: TrainConfig) -> int:
  return int(cfg.data.cache_gb * 2**30)


def to_device(batch: dict[str, np.ndarray], keys=DEVICE_KEYS, plan: sharding.ShardingPlan | None = None
              ) -> dict[str, jax.Array]:
  """The model arrays of a host batch as committed device arrays (uncommitted leaves in a jit argument recompile
  on the second call), split by rows over the plan's mesh when given."""
  return sharding.put_batch({k: batch[k] for k in keys if k in batch}, plan)


class Progress:
  """A tqdm bar (rate and ETA) when interactive, else a periodic log line with the same numbers."""

  def __init__(self, total: int, initial: int, desc: str, enabled: bool):
    self.total, self.n, self.desc, self.t0, self.n0 = total, initial, desc, time.time(), initial
    self.bar = None
    if enabled and sys.stderr.isatty():
      from tqdm import tqdm
      self.bar = tqdm(total=total, initial=initial, desc=desc, dynamic_ncols=True)
    self.last_log = 0.0

  def update(self, postfix: dict[str, float]) -> None:
    self.n += 1
    if self.bar is not None:
      self.bar.update(1)
      self.bar.set_postfix({k: f"{v:.3g}" for k, v in postfix.items()}, refresh=False)
      return
    now = time.time()
    if now - self.last_log > 10 or self.n == self.total:
      rate = (self.n - self.n0) / max(now - self.t0, 1e-9)
      eta = (self.total - self.n) / max(rate, 1e-9)
      extra = " ".join(f"{k}={v:.4g}" for k, v in postfix.items())
      log.info("%s %d/%d (%.2f it/s, ETA %.0fs) %s", self.desc, self.n, self.total, rate, eta, extra)
      self.last_log = now

  def close(self) -> None:
    if self.bar is not None:
      self.bar.close()


def _is_key(x) -> bool:
  return jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _rng_to_json(rng_state) -> list:
  """The model's RNG streams (LoRA dropout: typed keys and their uint32 counters) as JSON lists."""
  return [key_to_json(x) if _is_key(x) else np.asarray(x).tolist() for x in jax.tree.leaves(rng_state)]


def _rng_from_json(rng_state, data: list):
  leaves, treedef = jax.tree.flatten(rng_state)
  if len(leaves) != len(data):
    raise ValueError(f"checkpoint holds {len(data)} RNG leaves, the model has {len(leaves)}")
  return jax.tree.unflatten(treedef, [key_from_json(d) if _is_key(x) else jnp.asarray(d, x.dtype)
                                      for x, d in zip(leaves, data)])


def _restore(ckpt: Checkpointer, trainable, opt_state, rng, plan: sharding.ShardingPlan):
  """The checkpointed state, restored onto the shardings of the given (placed) state: any mesh shape."""
  (trainable, opt_state), meta = ckpt.restore((trainable, opt_state))
  return trainable, opt_state, plan.put_state(_rng_from_json(rng, meta["model_rng"])), meta


def _save(ckpt: Checkpointer, step: int, trainable, opt_state, rng, it_state: IteratorState, key, *, force=False):
  if ckpt.latest_step() == step:  # the periodic save already wrote this step
    return
  meta = {"step": step, "iterator": dataclasses.asdict(it_state), "key": key_to_json(key),
          "model_rng": _rng_to_json(rng)}
  ckpt.save(step, (trainable, opt_state), meta, force=force)


def _open_checkpoints(ctx: Context, phase: str, trainable, opt_state, rng):
  """The phase's checkpoint directory and its starting point: the latest checkpoint with `resume=true`, else step 0.
  -> (checkpointer, trainable, opt_state, rng, step, iterator state, checkpoint meta or None)."""
  ckpt = Checkpointer(ctx.run_dir / "checkpoints" / phase, keep=ctx.cfg.keep_checkpoints)
  if not (ctx.cfg.resume and ckpt.latest_step() is not None):
    return ckpt, trainable, opt_state, rng, 0, IteratorState(), None
  trainable, opt_state, rng, meta = _restore(ckpt, trainable, opt_state, rng, ctx.plan)
  return ckpt, trainable, opt_state, rng, int(meta["step"]), IteratorState(**meta["iterator"]), meta


def _phase_state(ctx: Context, phase: str, module, filt, opt: OptimConfig, n_steps: int):
  """Split `module` into (graphdef, trainable by `filt`, RNG, frozen), placed by the plan, with the phase's AdamW
  and its checkpoints opened (resumed with `resume=true`).
  -> (graphdef, trainable, rng, frozen, tx, schedule, opt_state, checkpointer, step, iterator state, meta or None)."""
  graphdef, trainable, rng, frozen = nnx.split(module, filt, nnx.RngState, ...)
  trainable, rng, frozen = ctx.plan.put_state((trainable, rng, frozen))
  tx, sched = S.make_optimizer(opt.lr, opt.schedule, n_steps, warmup_steps=opt.warmup_steps,
                               weight_decay=opt.weight_decay, b1=opt.b1, b2=opt.b2, grad_clip=opt.grad_clip)
  opt_state = ctx.plan.put_state(tx.init(trainable))
  ckpt, trainable, opt_state, rng, step, it_state, meta = _open_checkpoints(ctx, phase, trainable, opt_state, rng)
  return graphdef, trainable, rng, frozen, tx, sched, opt_state, ckpt, step, it_state, meta


def _host_metrics(metrics: dict[str, jax.Array]) -> dict[str, float]:
  return {k: float(v) for k, v in jax.device_get(metrics).items()}


# ----------------------------------------------------------------------------------------------------------------
# SFT
# ----------------------------------------------------------------------------------------------------------------

def _supervised_loop(ctx: Context, phase: str, update, state: tuple, step: int, n_steps: int, it: EpochIterator,
                     make_batch, ckpt: Checkpointer, row_of) -> tuple:
  """The step loop SFT and the vision warm-up share: prefetched batches from `it`, one jitted `update` per step,
  non-finite steps skipped and logged, a metrics row per `log_every` steps (`row_of(step, mean metrics, steps in
  the window, seconds, skipped so far, iterator state)`), periodic and final checkpoints of (trainable, optimizer
  state, RNG, iterator position). `state` = (trainable, opt_state, rng, frozen); returns its first three."""
  cfg = ctx.cfg
  trainable, opt_state, rng, frozen = state

  def indices():
    while True:
      idx = next(it)
      yield idx, dataclasses.replace(it.state)

  progress = Progress(n_steps, step, phase.replace("_", " "), cfg.progress)
  window: list[dict[str, float]] = []
  t_last, skipped_total = time.time(), 0
  stream = prefetch(lambda x: make_batch(x[0]), indices(), depth=4, workers=PREFETCH_WORKERS) \
      if step < n_steps else iter(())
  for (idx, state_after), batch in stream:
    if step >= n_steps:
      break
    trainable, opt_state, rng, m = update(trainable, opt_state, rng, frozen, batch)
    step += 1
    m = _host_metrics(m)
    if m["skipped"]:
      skipped_total += 1
      log.warning("%s step %d: non-finite loss/gradient (loss=%s, grad_norm=%s): update skipped, examples %s",
                  phase, step, m["loss"], m["grad_norm"], idx.tolist())
    window.append(m)
    if step % cfg.log_every == 0 or step == n_steps:
      dt, t_last = time.time() - t_last, time.time()
      mean = {k: float(np.mean([w[k] for w in window])) for k in window[0]}
      ctx.metrics.write(phase, step, row_of(step, mean, len(window), dt, skipped_total, state_after))
      window = []
    progress.update({"loss": m["loss"]})
    if cfg.checkpoint_every and step % cfg.checkpoint_every == 0:
      _save(ckpt, step, trainable, opt_state, rng, state_after, jax.random.key(cfg.seed))
  progress.close()
  _save(ckpt, step, trainable, opt_state, rng, it.state, jax.random.key(cfg.seed), force=True)
  ckpt.close()
  return trainable, opt_state, rng


def warm_up_vision(ctx: Context, model, examples: list[TrainExample]) -> None:
  """`vision_warmup.steps` steps of the box-regression warm-up (endovla_jax.train.grounding) on the distinct
  training frames; updates `model.visual` in place. Checkpointed and resumed like SFT (its own directory); a run
  that resumes after the warm-up finished restores the warmed-up tower without training again."""
  cfg, wcfg = ctx.cfg, ctx.cfg.vision_warmup
  frames = G.FrameSet.from_examples(examples)
  if len(frames) < wcfg.batch_size:
    raise ValueError(f"vision_warmup: {len(frames)} training frames with a box, fewer than one batch of "
                     f"{wcfg.batch_size}")
  batcher = Batcher(ctx.processor, model.cfg, [examples[int(i)] for i in frames.example_index], with_answer=False,
                    pixel_cache=ctx.pixels)
  merge = model.cfg.vision.spatial_merge_size
  make_batch = lambda idx: G.grounding_batch(batcher.batch(idx), batcher.examples, ctx.processor, merge)
  grounding = G.GroundingModel(model.visual, model.cfg.vision.out_hidden_size, rngs=nnx.Rngs(cfg.seed))
  graphdef, trainable, rng, frozen = nnx.split(grounding, nnx.Param, nnx.RngState, ...)
  trainable, rng, frozen = ctx.plan.put_state((trainable, rng, frozen))
  tx, sched = S.make_optimizer(wcfg.lr, "cosine", wcfg.steps, weight_decay=wcfg.weight_decay, grad_clip=0.0)
  opt_state = ctx.plan.put_state(tx.init(trainable))
  ckpt, trainable, opt_state, rng, step, it_state, meta = _open_checkpoints(ctx, "vision_warmup", trainable,
                                                                            opt_state, rng)
  if meta is not None:
    log.info("vision warm-up: resumed from step %d of %d", step, wcfg.steps)
  if step < wcfg.steps:
    log.info("vision warm-up: %d steps of %d frames (%d distinct training frames with a box)", wcfg.steps,
             wcfg.batch_size, len(frames))
  update = S.make_update_step(graphdef, tx, G.grounding_loss, ctx.plan)
  it = EpochIterator(len(frames), wcfg.batch_size, cfg.seed, it_state)
  row_of = lambda step, mean, n, dt, skipped, _: {
      "loss": mean["loss"], "iou": mean["iou"], "grad_norm": mean["grad_norm"], "lr": float(sched(step - 1)),
      "skipped": skipped, "samples_per_s": n * wcfg.batch_size / dt}
  trainable, opt_state, rng = _supervised_loop(
      ctx, "vision_warmup", update, (trainable, opt_state, rng, frozen), step, wcfg.steps, it,
      lambda idx: to_device(make_batch(idx), keys=G.BATCH_KEYS, plan=ctx.plan), ckpt, row_of)
  grounding = nnx.merge(graphdef, trainable, rng, frozen)
  nnx.update(model.visual, nnx.state(grounding.visual))
  held_out = held_out_grounding_iou(ctx, grounding, batcher.cfg, merge, wcfg.batch_size)
  if held_out is not None:
    ctx.metrics.write("vision_warmup_eval", wcfg.steps, {"iou": held_out})
    log.info("vision warm-up: held-out box IoU of the warm-up head %.3f", held_out)


def held_out_grounding_iou(ctx: Context, grounding, model_cfg, merge: int, batch_size: int) -> float | None:
  """Mean IoU of the warm-up head's boxes on the eval split's frames (None without eval frames with a box)."""
  examples = make_examples(ctx.eval.samples, "ia", target_names=ctx.cfg.target_names)
  frames = G.FrameSet.from_examples(examples)
  if not len(frames):
    return None
  batcher = Batcher(ctx.processor, model_cfg, [examples[int(i)] for i in frames.example_index], with_answer=False,
                    pixel_cache=ctx.pixels)
  graphdef, state = nnx.split(grounding)
  predict = jax.jit(lambda st, b: G.centre_box_iou(nnx.merge(graphdef, st)(b), b["gt_box_b4"]))
  ious = []
  for start in range(0, len(frames), batch_size):
    idx = np.arange(start, start + batch_size) % len(frames)  # wrap around: one static shape
    n_real = min(batch_size, len(frames) - start)
    batch = to_device(G.grounding_batch(batcher.batch(idx), batcher.examples, ctx.processor, merge),
                      keys=G.BATCH_KEYS)
    ious.append(np.asarray(predict(state, batch))[:n_real])
  return float(np.mean(np.concatenate(ious)))


class TowerFeatureCache:
  """The vision tower's `features` of every distinct training frame, computed once before SFT when the tower is
  frozen there: each step then runs only the merger and the decoder on them (the tower's forward is ~15% of a tiny
  model's SFT step on a CPU). Host memory: frames x patches x embed_dim floats (69 MB for the tiny preset's 1053
  frames); `data.cache_tower_features` turns it on."""

  def __init__(self, visual, batcher: Batcher, chunk: int = 16):
    graphdef, state = nnx.split(visual)
    features = jax.jit(lambda st, b: nnx.merge(graphdef, st).features(
        b["pixel_values_np"], b["image_pos_hw_n2"], b["image_segment_n"]))
    self._by_frame: dict[tuple[str, str], np.ndarray] = {}
    order = G.FrameSet.from_examples(batcher.examples).example_index.tolist()
    for start in range(0, len(order), chunk):
      idx = np.asarray(order[start:start + chunk] + order[:max(0, start + chunk - len(order))])  # one shape
      b = batcher.batch(idx)
      f = np.asarray(features(state, to_device(b, keys=("pixel_values_np", "image_pos_hw_n2", "image_segment_n"))))
      for row, i in enumerate(idx[:min(chunk, len(order) - start)]):
        e = batcher.examples[int(i)]
        self._by_frame[(e.image_path, e.flip)] = f[row] if f.ndim == 3 else f[b["image_segment_n"] == row]

  def batch(self, batch: dict[str, np.ndarray], examples) -> dict[str, np.ndarray]:
    """A Batcher batch with `vision_features_np` (same layout as its pixels: stacked rows or packed patches,
    zero padding) in place of `pixel_values_np`."""
    rows = [self._by_frame[(e.image_path, e.flip)] for e in (examples[int(i)] for i in batch["example_index_b"])]
    pixels = batch.pop("pixel_values_np")
    if pixels.ndim == 3:
      batch["vision_features_np"] = np.stack(rows)
    else:
      packed = np.zeros((pixels.shape[0], rows[0].shape[-1]), rows[0].dtype)
      seg = batch["image_segment_n"]
      for r, f in enumerate(rows):
        packed[seg == r] = f
      batch["vision_features_np"] = packed
    return batch


def tower_is_frozen(trainable) -> bool:
  """No trainable leaf (weight or adapter) inside the vision tower's patch embedding or blocks."""
  return not any(G.is_tower_weight(path, None) for path, _ in nnx.to_flat_state(trainable))


def run_sft(ctx: Context, model) -> Any:
  cfg, opt = ctx.cfg, ctx.cfg.sft
  examples = train_examples(ctx)
  warmed_up = cfg.vision_warmup.steps > 0
  if warmed_up:
    warm_up_vision(ctx, model, examples)
  batcher = Batcher(ctx.processor, model.cfg, examples, pixel_cache=ctx.pixels)
  n_steps = total_steps(opt, len(examples))
  if opt.trainable == "lora":
    lcfg = lora_config(cfg)
    if not has_lora(model):
      L.apply_lora(model, lcfg, nnx.Rngs(cfg.seed))
    filt = L.trainable_filter(lcfg)
  elif opt.trainable == "full":
    filt = nnx.All(nnx.Param, nnx.Not(G.is_tower_weight)) if warmed_up and cfg.vision_warmup.freeze else nnx.Param
  else:
    raise ValueError(f"sft.trainable={opt.trainable!r}: expected 'lora' or 'full'")
  readout_weight = cfg.box_readout.weight
  if readout_weight < 0:
    raise ValueError(f"box_readout.weight={readout_weight}: expected >= 0")
  module, loss_fn, batch_keys = model, S.sft_loss, DEVICE_KEYS
  if readout_weight > 0:
    module = G.ReadoutModel(model, model.cfg.text.hidden_size, rngs=nnx.Rngs(cfg.seed))
    filt, loss_fn = nnx.Any(filt, nnx.PathContains("box_readout")), G.readout_sft_loss(readout_weight)
    batch_keys = DEVICE_KEYS + ("gt_box_b4",)
  graphdef, trainable, rng, frozen, tx, sched, opt_state, ckpt, step, it_state, meta = _phase_state(
      ctx, "sft", module, filt, opt, n_steps)
  if meta is not None:
    log.info("sft: resumed from step %d (epoch %d, example %d)", step, it_state.epoch, it_state.cursor)
  n_params = sum(x.size for x in jax.tree.leaves(trainable))
  log.info("sft: %d examples, %d steps of batch %d, sequence length %d, %d trainable parameters (%s)",
           len(examples), n_steps, opt.batch_size, batcher.seq_len, n_params, opt.trainable)
  update = S.make_update_step(graphdef, tx, loss_fn, ctx.plan)
  it = EpochIterator(len(examples), opt.batch_size, cfg.seed, it_state)

  def row_of(step, mean, n, dt, skipped, state_after):
    return {"loss": mean["loss"], **{k: mean[k] for k in ("ce", "box_mse") if k in mean},
            "grad_norm": mean["grad_norm"], "lr": float(sched(step - 1)),
            "skipped": skipped, "samples_per_s": n * opt.batch_size / dt,
            "tokens_per_s": n * opt.batch_size * batcher.seq_len / dt, "epoch": state_after.epoch}

  features = None
  if cfg.data.cache_tower_features and step < n_steps:
    if tower_is_frozen(trainable):
      log.info("sft: the vision tower is frozen: computing its features of the training frames once")
      features = TowerFeatureCache(model.visual, batcher)
      batch_keys = batch_keys + ("vision_features_np",)
    else:
      log.info("sft: data.cache_tower_features is on but the vision tower trains: features computed every step")

  def make_batch(idx):
    batch = batcher.batch(idx)
    if features is not None:
      batch = features.batch(batch, batcher.examples)
    if readout_weight > 0:
      ex = [batcher.examples[int(i)] for i in idx]
      batch["gt_box_b4"] = G.box_targets(batch["gt_bbox_b4"], [e.sample.width for e in ex],
                                         [e.sample.height for e in ex])
    return to_device(batch, keys=batch_keys, plan=ctx.plan)
  trainable, opt_state, rng = _supervised_loop(
      ctx, "sft", update, (trainable, opt_state, rng, frozen), step, n_steps, it, make_batch, ckpt, row_of)
  module = nnx.merge(graphdef, trainable, rng, frozen)
  model = module.model if readout_weight > 0 else module
  export(ctx, model, "sft", opt.trainable)
  return model


def export(ctx: Context, model, phase: str, trainable: str) -> None:
  """PEFT adapters for LoRA phases; a full HF checkpoint (weights + tokenizer + preprocessor) otherwise.
  Several processes: every one gathers the sharded weights, process 0 writes."""
  if jax.process_count() > 1:
    nnx.update(model, sharding.to_host(nnx.state(model)))
    if not is_primary():
      return
  if trainable == "lora":
    L.export_peft(model, lora_config(ctx.cfg), str(ctx.run_dir / "adapters" / phase),
                  base_model_name_or_path=str(ctx.model_dir))
  else:
    out = ctx.run_dir / "model" / phase
    save_pretrained(model, str(out))
    ctx.processor.tokenizer.save_pretrained(str(out))
    ctx.processor.image_config.save(out)


# ----------------------------------------------------------------------------------------------------------------
# GRPO
# ----------------------------------------------------------------------------------------------------------------

def repeat_groups(batch: dict[str, np.ndarray], g: int) -> dict[str, np.ndarray]:
  """Each prompt row repeated g times (rows b*g .. b*g+g-1), its image too (stacked layout: one per row)."""
  if "pixel_values_np" in batch and batch["pixel_values_np"].ndim != 3:
    raise ValueError("repeat_groups needs the stacked image layout (one equal-size image per prompt)")
  return {k: np.repeat(v, g, axis=1 if k == "position_ids_3bt" else 0) for k, v in batch.items()}


def assemble_sequences(prompt: dict[str, np.ndarray], tokens_bn: np.ndarray, mask_bn: np.ndarray
                       ) -> dict[str, np.ndarray]:
  """Left-padded prompts + sampled completions -> full sequences for the policy/reference forward passes.

  The completion's j-th token takes M-RoPE position (prompt max + 1 + j) on all three axes, as in generation;
  `completion_mask_bt` is aligned with next-token log-probs (index t scores token t + 1).
  """
  ids = np.concatenate([prompt["input_ids_bt"], tokens_bn.astype(np.int32)], axis=1)
  attn = np.concatenate([prompt["attention_mask_bt"], mask_bn.astype(np.int32)], axis=1)
  pos = prompt["position_ids_3bt"]
  start_b = pos.max(axis=(0, 2)) + 1
  n = tokens_bn.shape[1]
  comp_pos = np.broadcast_to((start_b[:, None] + np.arange(n)[None])[None], (3,) + tokens_bn.shape)
  t = prompt["input_ids_bt"].shape[1]
  out = {k: v for k, v in prompt.items() if k in ("pixel_values_np", "image_pos_hw_n2", "image_segment_n")}
  out.update(input_ids_bt=ids, attention_mask_bt=attn,
             position_ids_3bt=np.concatenate([pos, comp_pos.astype(np.int32)], axis=2),
             completion_mask_bt=np.concatenate([np.zeros((ids.shape[0], t - 1), np.int32),
                                                mask_bn.astype(np.int32)], axis=1),
             # the loss needs logits at the completion only (t - 1 scores the first completion token)
             target_pos_bk=np.broadcast_to(t - 1 + np.arange(n, dtype=np.int32), tokens_bn.shape).copy())
  return out


def run_rft(ctx: Context, model) -> Any:
  cfg, opt, rl = ctx.cfg, ctx.cfg.rft, ctx.cfg.rl
  examples = train_examples(ctx)
  batcher = Batcher(ctx.processor, model.cfg, examples, with_answer=False, pixel_cache=ctx.pixels)
  n_steps = total_steps(opt, len(examples))
  lcfg = lora_config(cfg)
  if not has_lora(model):
    L.apply_lora(model, lcfg, nnx.Rngs(cfg.seed + 1))
  filt = L.trainable_filter(lcfg)
  # The reference policy: the same state under a graphdef with adapters off (no second copy of the weights).
  L.set_lora_enabled(model, False)
  graphdef_ref = nnx.split(model, filt, nnx.RngState, ...)[0]
  L.set_lora_enabled(model, True)
  graphdef, trainable, rng, frozen, tx, sched, opt_state, ckpt, step, it_state, meta = _phase_state(
      ctx, "rft", model, filt, opt, n_steps)
  key = jax.random.key(cfg.seed)
  if meta is not None:
    key = key_from_json(meta["key"])
    log.info("rft: resumed from step %d", step)
  tables = build_parser_tables(ctx.processor.tokenizer, vocab_size=model.cfg.text.vocab_size,
                               stop_ids=model.cfg.eos_token_ids)
  weights = RewardWeights(iou=rl.weights.iou, ma=rl.weights.ma, format=rl.weights.format)
  sampling = SamplingConfig(max_new_tokens=rl.max_new_tokens, temperature=rl.temperature, top_k=rl.top_k,
                            top_p=rl.top_p)
  answer_grammar = build_grammar(ctx.processor.tokenizer, vocab_size=model.cfg.text.vocab_size,
                                 stop_ids=model.cfg.eos_token_ids) if rl.constrained else None
  # (every rollout samples the current weights as `state=`, which runs without batch 1's MLP copies: none made)
  sampler = Sampler((graphdef, nnx.merge_state(trainable, rng, frozen)), sampling, plan=ctx.plan, mlp_copies="none")
  loss_fn = lambda m, b: S.grpo_loss(m, b, beta=rl.beta, eps_low=rl.eps_low, eps_high=rl.eps_high,
                                     aggregation=rl.aggregation, max_completion_length=rl.max_new_tokens)
  update = S.make_update_step(graphdef, tx, loss_fn, ctx.plan)
  reward_fn = jax.jit(lambda toks, mask, bb, act, pt: compute_rewards(toks, mask, bb, act, pt, tables, weights))
  it = EpochIterator(len(examples), opt.batch_size, cfg.seed, it_state)
  log.info("rft: %d prompts, %d steps of %d prompts x G=%d, beta=%g, eps=%g, mu=%d, aggregation=%s", len(examples),
           n_steps, opt.batch_size, rl.group_size, rl.beta, rl.eps_low, rl.mu, rl.aggregation)
  progress = Progress(n_steps, step, "rft", cfg.progress)
  while step < n_steps:
    t0 = time.time()
    idx = next(it)
    prompts = repeat_groups(batcher.batch(idx, padding_side="left"), rl.group_size)
    key_step = jax.random.fold_in(key, step)
    constraint = None if answer_grammar is None else grammar_constraint(
        answer_grammar, [int(p) for p in prompts["prompt_type_b"]])
    out = sampler(prompts, key_step, constraint=constraint, state=nnx.merge_state(trainable, rng, frozen))
    total, terms = reward_fn(out.tokens_bn, out.mask_bn, prompts["gt_bbox_b4"], prompts["gt_action_b2"],
                             prompts["prompt_type_b"])
    adv = grpo.group_advantages(total, rl.group_size, scale=rl.advantage_scale)
    tokens_np, mask_np = sharding.to_host((out.tokens_bn, out.mask_bn))
    seq = to_device(assemble_sequences(prompts, tokens_np, mask_np), keys=DEVICE_KEYS + ("completion_mask_bt",),
                    plan=ctx.plan)
    seq["advantages_b"] = adv
    t_roll = time.time() - t0
    if rl.beta != 0.0:
      seq["ref_logp_bt"] = S.sequence_logprobs(graphdef_ref, (trainable, rng, frozen), seq, plan=ctx.plan)
    if rl.mu > 1:
      seq["old_logp_bt"] = S.sequence_logprobs(graphdef, (trainable, rng, frozen), seq, plan=ctx.plan)
    for _ in range(rl.mu):
      trainable, opt_state, rng, m = update(trainable, opt_state, rng, frozen, seq)
    step += 1
    m = _host_metrics(m)
    if m["skipped"]:
      log.warning("rft step %d: non-finite loss/gradient: update skipped (prompts %s)", step, idx.tolist())
    comp_len = mask_np.sum(axis=1)
    total_np, terms_np = sharding.to_host((total, dict(terms)))
    dt = time.time() - t0
    row = {"loss": m["loss"], "grad_norm": m["grad_norm"], "lr": float(sched(step - 1)), "kl": m["kl"],
           "clip_region": m["clip_region"], "skipped": m["skipped"],
           "reward/total": float(total_np.mean()), "reward/total_std": float(total_np.std()),
           **{f"reward/{k}": float(v.mean()) for k, v in terms_np.items()},
           **{f"reward/{k}_std": float(v.std()) for k, v in terms_np.items()},
           "completion_length": float(comp_len.mean()), "rollout_s": t_roll, "step_s": dt,
           "samples_per_s": len(comp_len) / dt, "tokens_per_s": float(comp_len.sum()) / dt}
    ctx.metrics.write("rft", step, row)
    progress.update({"reward": row["reward/total"], "kl": row["kl"]})
    if cfg.checkpoint_every and step % cfg.checkpoint_every == 0:
      _save(ckpt, step, trainable, opt_state, rng, it.state, key)
  progress.close()
  _save(ckpt, step, trainable, opt_state, rng, it.state, key, force=True)
  ckpt.close()
  model = nnx.merge(graphdef, trainable, rng, frozen)
  export(ctx, model, "rft", "lora")
  return model


def init_rft_model(ctx: Context):
  """The starting point of a stand-alone rft run: `init_from=<sft run dir>` or the base model."""
  src = ctx.cfg.init_from
  if not src:
    return load_model(ctx)
  src = Path(src).expanduser()
  full = src / "model" / "sft"
  if (full / "config.json").exists():  # a full fine-tune: its weights become the base (and the reference)
    model, _ = load_pretrained(str(full), **load_options(ctx.cfg.model))
    return model
  adapters = src / "adapters" / "sft"
  if (adapters / "adapter_model.safetensors").exists():
    model = load_model(ctx)
    L.load_peft(model, str(adapters), rngs=nnx.Rngs(ctx.cfg.seed))
    if ctx.cfg.rl.init_mode == "merge":
      model = L.merge_lora(model)
    return model
  raise FileNotFoundError(f"init_from={src}: neither model/sft/config.json nor adapters/sft/adapter_model"
                          f".safetensors found (is it a finished sft run directory?)")


# ----------------------------------------------------------------------------------------------------------------
# Evaluation on the held-out split
# ----------------------------------------------------------------------------------------------------------------

def evaluate_split(ctx: Context, model, *, max_new_tokens: int = 24) -> dict[str, Any]:
  """Greedy answers on every eval example of the run's prompt types -> offline metrics (eval.json) and
  predictions.jsonl (prompt type, GT, parsed prediction, text per example)."""
  cfg = ctx.cfg
  types = prompt_types(cfg.prompt)
  examples: list[TrainExample] = make_examples(ctx.eval.samples, cfg.prompt, draw_box=cfg.data.draw_box,
                                               target_names=cfg.target_names, paper_wording=cfg.paper_wording)
  if not examples:
    raise ValueError("the eval split is empty: nothing to evaluate")
  batcher = Batcher(ctx.processor, model.cfg, examples, with_answer=False, pixel_cache=ctx.pixels)
  tables = build_parser_tables(ctx.processor.tokenizer, vocab_size=model.cfg.text.vocab_size,
                               stop_ids=model.cfg.eos_token_ids)
  parse = jax.jit(lambda t, m, p: parse_tokens(t, m, p, tables))
  bs = min(cfg.eval_batch_size, len(examples))
  sampler = Sampler(model, SamplingConfig(max_new_tokens=max_new_tokens, temperature=0.0), plan=ctx.plan,
                    mlp_copies="auto" if bs == 1 else "none")  # the copies serve batch 1's decode step only
  preds, records = [], []
  progress = Progress(-(-len(examples) // bs), 0, "eval", cfg.progress)
  for start in range(0, len(examples), bs):
    idx = np.arange(start, start + bs) % len(examples)  # the last batch wraps around: one static shape
    n_real = min(bs, len(examples) - start)
    batch = batcher.batch(idx, padding_side="left")
    out = sampler(batch, jax.random.key(0))
    parsed = sharding.to_host(parse(out.tokens_bn, out.mask_bn, batch["prompt_type_b"]))
    tokens, mask = sharding.to_host((out.tokens_bn, out.mask_bn))
    for r in range(n_real):
      e = examples[int(idx[r])]
      valid = bool(parsed.valid_b[r])
      bbox = tuple(float(v) for v in parsed.bbox_b4[r]) if valid and e.prompt_type == "ib" else None
      action = tuple(int(v) for v in parsed.action_b2[r])
      preds.append(Prediction(e.sample.task, e.prompt_type, tuple(e.sample.action), tuple(e.sample.bbox), valid,
                              action, bbox))
      text = ctx.processor.decode(tokens[r][mask[r] > 0])
      records.append({"image": e.image_path, "task": e.sample.task, "prompt_type": e.prompt_type,
                      "gt_action": list(e.sample.action), "gt_bbox": list(e.sample.bbox), "valid": valid,
                      "action": list(action), "bbox": list(bbox) if bbox else None, "text": text})
    progress.update({})
  progress.close()
  result = offline_metrics(preds)
  result["prompt_types"] = list(types)
  result["n_examples"] = len(examples)
  if is_primary():
    with open(ctx.run_dir / "predictions.jsonl", "w") as f:
      for r in records:
        f.write(json.dumps(r) + "\n")
  return result


# ----------------------------------------------------------------------------------------------------------------
# Entry
# ----------------------------------------------------------------------------------------------------------------

def run(cfg: TrainConfig, run_dir: Path) -> dict[str, Any]:
  """Runs the configured phase(s) in `run_dir`; returns the eval result (also written to eval.json)."""
  if cfg.phase not in ("sft", "rft", "dft", "base"):
    raise ValueError(f"phase={cfg.phase!r}: expected sft, rft, dft or base (use +phase=...)")
  from omegaconf import OmegaConf
  if is_primary():
    write_provenance(run_dir, OmegaConf.to_yaml(OmegaConf.structured(cfg)))
  ctx = build(cfg, run_dir)
  try:
    if cfg.phase == "sft":
      model = run_sft(ctx, load_model(ctx))
    elif cfg.phase == "rft":
      model = run_rft(ctx, init_rft_model(ctx))
    elif cfg.phase == "dft":
      model = run_sft(ctx, load_model(ctx))
      if cfg.rl.init_mode == "merge" and has_lora(model):
        model = L.merge_lora(model)
      model = run_rft(ctx, model)
    else:
      model = load_model(ctx)
    result: dict[str, Any] = {}
    if cfg.eval_at_end:
      result = evaluate_split(ctx, model)
      result["phase"] = cfg.phase
      if is_primary():
        (run_dir / "eval.json").write_text(json.dumps(result, indent=2))
      summary = {k: round(v, 4) for k, v in result["metrics"].items() if k.startswith("all/") or "/n" not in k}
      log.info("eval: %s", json.dumps(summary))
    if is_primary():
      save_plots(ctx, result)
    return result
  finally:
    ctx.metrics.close()


def save_plots(ctx: Context, result: dict[str, Any]) -> None:
  """Curves of the run as PNGs next to its metrics (reward curves for rft, loss for sft and the warm-up)."""
  from endovla_jax.analysis import RL_CURVES, SFT_CURVES, VISION_WARMUP_CURVES, load_runs, plot_curves
  import matplotlib.pyplot as plt
  runs = load_runs([ctx.run_dir])
  phases = {r["phase"] for rows in runs.values() for r in rows}
  for phase, keys in (("vision_warmup", VISION_WARMUP_CURVES), ("sft", SFT_CURVES), ("rft", RL_CURVES)):
    if phase in phases:
      fig = plot_curves(runs, keys, phase=phase, window=5)
      fig.savefig(ctx.run_dir / f"curves_{phase}.png", dpi=100)
      plt.close(fig)
