"""LoRA on `Qwen2VL`: attach adapters by module-name regex, switch them off (GRPO reference policy), merge them,
export them in PEFT format, and split state into trainable and frozen parts for optax.

Module names are transformers' in-memory names (`model.language_model.layers.3.self_attn.q_proj`,
`model.visual.merger.mlp.0`), i.e. what PEFT matches `target_modules` against, so a regex written for PEFT works
here and the export needs no renaming.

Training pattern (base weights never get gradients or optimizer state):
  graphdef, trainable, frozen = nnx.split(model, trainable_filter(lora_cfg), ...)
  grads = jax.grad(lambda t: loss(nnx.merge(graphdef, t, frozen)))(trainable)
"""

from __future__ import annotations

import dataclasses
import json
import os
import re

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from safetensors.numpy import save_file

from endovla_jax.model.hf_io import hf_tensors, module_name
from endovla_jax.model.layers import LoRA, Linear
from endovla_jax.model.qwen2vl import Qwen2VL

LLM_LINEARS = r"model\.language_model\.layers\.\d+\.(self_attn\.(q|k|v|o)_proj|mlp\.(gate|up|down)_proj)"
MERGER_PATH = ("visual", "merger")


@dataclasses.dataclass(frozen=True)
class LoRAConfig:
  """Adapters `x A B * alpha / rank` (PEFT's scale) on the Linear layers whose full module name matches
  `target_regex`; `train_merger` also makes the vision merger's own weights trainable (PEFT modules_to_save)."""
  rank: int = 8
  alpha: float = 16.0
  dropout: float = 0.0
  target_regex: str = LLM_LINEARS
  train_merger: bool = False


def _linears(model: nnx.Module):
  for path, node in nnx.iter_graph(model):
    if isinstance(node, Linear):
      yield module_name(path), node


def apply_lora(model: Qwen2VL, cfg: LoRAConfig, rngs: nnx.Rngs) -> list[str]:
  """Attaches fresh adapters (B = 0, so logits are unchanged) in place; returns the adapted module names."""
  pattern = re.compile(cfg.target_regex)
  names = []
  for name, linear in _linears(model):
    if pattern.fullmatch(name):
      linear.lora = LoRA(linear.in_features, linear.out_features, rank=cfg.rank, alpha=cfg.alpha,
                         dropout=cfg.dropout, param_dtype=linear.kernel[...].dtype, rngs=rngs)
      names.append(name)
  if not names:
    raise ValueError(f"LoRA target_regex {cfg.target_regex!r} matches no Linear layer; names look like "
                     f"{next(_linears(model))[0]!r}")
  return names


def set_lora_enabled(model: Qwen2VL, enabled: bool) -> None:
  """Turns every adapter on or off in place (off = the base model, e.g. GRPO's reference policy). The flag is
  static: `nnx.split` after toggling gives a second graphdef over the same state."""
  for _, linear in _linears(model):
    if linear.lora is not None:
      linear.lora.enabled = enabled


def merge_lora(model: Qwen2VL) -> Qwen2VL:
  """A copy of `model` with W + A B * scale folded into each adapted kernel and no adapters (enabled ones only)."""
  merged = nnx.clone(model)
  for _, linear in _linears(merged):
    if linear.lora is not None:
      if linear.lora.enabled:
        lora = linear.lora
        kernel = linear.kernel[...]
        delta = lora.lora_a[...].astype(jnp.float32) @ lora.lora_b[...].astype(jnp.float32) * lora.scale
        linear.kernel[...] = (kernel.astype(jnp.float32) + delta).astype(kernel.dtype)
      linear.lora = None
  return merged


def trainable_filter(cfg: LoRAConfig):
  """nnx filter of the trainable state: every LoRAParam, plus the merger's parameters if `train_merger`."""
  if cfg.train_merger:
    return nnx.Any(nnx.LoRAParam, nnx.All(nnx.Param, nnx.PathContains("merger")))
  return nnx.LoRAParam


def split_trainable(model: Qwen2VL, cfg: LoRAConfig):
  """(graphdef, trainable state, frozen state) for an optax loop over the trainable part only."""
  return nnx.split(model, trainable_filter(cfg), ...)


def export_peft(model: Qwen2VL, cfg: LoRAConfig, path: str, *, base_model_name_or_path: str | None = None) -> None:
  """Writes adapter_config.json + adapter_model.safetensors that `peft.PeftModel.from_pretrained(hf_model, path)`
  loads onto transformers' `Qwen2VLForConditionalGeneration` (peft 0.22 key names, lora_A (r, in), lora_B (out, r))."""
  tensors, targets = {}, []
  for name, linear in _linears(model):
    if linear.lora is None:
      continue
    targets.append(name)
    tensors[f"base_model.model.{name}.lora_A.weight"] = np.asarray(jax.device_get(linear.lora.lora_a[...])).T
    tensors[f"base_model.model.{name}.lora_B.weight"] = np.asarray(jax.device_get(linear.lora.lora_b[...])).T
  if not targets:
    raise ValueError("export_peft: the model has no LoRA adapters (call apply_lora first)")
  modules_to_save = None
  if cfg.train_merger:
    modules_to_save = [module_name(MERGER_PATH)]
    merger_params = nnx.All(nnx.Param, nnx.Not(nnx.LoRAParam), nnx.PathContains("merger"))
    tensors.update({f"base_model.model.{n}": t for n, t in hf_tensors(model, merger_params, layout="memory")})
  os.makedirs(path, exist_ok=True)
  save_file({k: np.ascontiguousarray(v) for k, v in tensors.items()},
            os.path.join(path, "adapter_model.safetensors"), metadata={"format": "pt"})
  adapter_config = {
      "peft_type": "LORA", "task_type": None, "r": cfg.rank, "lora_alpha": cfg.alpha,
      "lora_dropout": cfg.dropout, "target_modules": sorted(targets), "modules_to_save": modules_to_save,
      "bias": "none", "fan_in_fan_out": False, "use_rslora": False, "use_dora": False, "init_lora_weights": True,
      "inference_mode": True, "base_model_name_or_path": base_model_name_or_path,
  }
  with open(os.path.join(path, "adapter_config.json"), "w") as f:
    json.dump(adapter_config, f, indent=2)


def load_peft(model: Qwen2VL, path: str, *, rngs: nnx.Rngs) -> LoRAConfig:
  """Attaches the adapters of a PEFT directory (adapter_config.json + adapter_model.safetensors, as `export_peft`
  or peft's `save_pretrained` write them) to `model` in place, and returns their LoRAConfig. Every tensor must
  find its layer with the right shape, and every adapted layer needs both A and B: mismatches raise one error
  listing them."""
  from safetensors.numpy import load_file

  from endovla_jax.model.hf_io import _entries
  cfg_path, weights_path = os.path.join(path, "adapter_config.json"), os.path.join(path, "adapter_model.safetensors")
  for p in (cfg_path, weights_path):
    if not os.path.isfile(p):
      raise FileNotFoundError(f"{p}: missing (expected a PEFT adapter directory)")
  with open(cfg_path) as f:
    ac = json.load(f)
  if ac.get("peft_type") != "LORA" or ac.get("use_dora") or ac.get("use_rslora"):
    raise ValueError(f"{cfg_path}: only plain LoRA adapters are supported (peft_type LORA, no DoRA / rsLoRA)")
  tensors = load_file(weights_path)
  prefix = "base_model.model."
  linears = dict(_linears(model))
  problems, seen = [], set()
  for key in sorted(tensors):
    m = re.fullmatch(rf"{re.escape(prefix)}(.+)\.lora_([AB])\.weight", key)
    if m is None:
      continue
    name, which = m.groups()
    linear = linears.get(name)
    if linear is None:
      problems.append(f"{key}: no Linear layer {name!r} in the model")
      continue
    if linear.lora is None:
      linear.lora = LoRA(linear.in_features, linear.out_features, rank=int(ac["r"]), alpha=float(ac["lora_alpha"]),
                         dropout=float(ac.get("lora_dropout") or 0.0), param_dtype=linear.kernel[...].dtype, rngs=rngs)
    var = linear.lora.lora_a if which == "A" else linear.lora.lora_b
    value = tensors[key].T
    if value.shape != var[...].shape:
      problems.append(f"{key}: shape {tensors[key].shape}, expected {var[...].shape[::-1]}")
      continue
    var[...] = jnp.asarray(value, var[...].dtype)
    seen.add((name, which))
  names = {n for n, _ in seen}
  problems += [f"{n}: has lora_{w} but not lora_{'B' if w == 'A' else 'A'}" for n, w in seen
               if (n, "B" if w == "A" else "A") not in seen]
  merger = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix) and ".lora_" not in k}
  if merger:
    entries = {e.memory_name: e for e in _entries(model, nnx.All(nnx.Param, nnx.Not(nnx.LoRAParam))).values()}
    for name, value in merger.items():
      e = entries.get(name)
      if e is None or tuple(value.shape) != tuple(e.hf_shape):
        problems.append(f"{prefix}{name}: no parameter of shape {value.shape} with that name")
        continue
      e.var[...] = jnp.asarray(e.from_hf(value), e.var[...].dtype)
  if problems:
    raise ValueError(f"{weights_path}: cannot load onto the model:\n  " + "\n  ".join(problems))
  if not names:
    raise ValueError(f"{weights_path}: no LoRA tensors found (keys look like {next(iter(tensors), None)!r})")
  return LoRAConfig(rank=int(ac["r"]), alpha=float(ac["lora_alpha"]), dropout=float(ac.get("lora_dropout") or 0.0),
                    target_regex="|".join(re.escape(n) for n in sorted(names)), train_merger=bool(merger))
