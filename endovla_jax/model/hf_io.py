"""Hugging Face checkpoint directories <-> `Qwen2VL`: config.json + safetensors, no network, no pickles.

Names: transformers 5 saves the hub layout (`model.layers.*`, `model.embed_tokens.*`, `model.norm.*`,
`visual.*`, `lm_head.weight`); the in-memory layout (`model.language_model.*`, `model.visual.*`) is accepted too.
Torch linears are (out, in) and ours (in, out); the Conv3d patch embed (E, C, T, P, P) is our (C*T*P*P, E) kernel.
Tensors are read one at a time (safetensors numpy API, memory-mapped) and put on device as they are converted,
so a 7B checkpoint never sits in host memory twice.
"""

from __future__ import annotations

import json
import os
import re
from typing import Callable, Iterator

import jax
import jax.numpy as jnp
import ml_dtypes  # noqa: F401  registers bfloat16 with numpy: safetensors' numpy API then reads/writes BF16
import numpy as np
from flax import nnx
from safetensors import safe_open
from safetensors.numpy import save_file

from endovla_jax.model.config import Qwen2VLConfig
from endovla_jax.model.qwen2vl import Qwen2VL

INDEX_FILE = "model.safetensors.index.json"
SINGLE_FILE = "model.safetensors"
BASE_PARAMS = nnx.All(nnx.Param, nnx.Not(nnx.LoRAParam))


def module_name(path: tuple, layout: str = "memory") -> str:
  """Our module path -> transformers module name: ('language_model', 'layers', 0, 'mlp', 'up_proj') ->
  'model.language_model.layers.0.mlp.up_proj' (layout 'memory', as PEFT sees it) or 'model.layers.0.mlp.up_proj'
  (layout 'hub', as checkpoint files store it)."""
  parts = [str(p) for p in path]
  parts = [{"mlp_0": "mlp.0", "mlp_2": "mlp.2"}.get(p, p) for p in parts]
  if parts[:2] == ["visual", "patch_embed"]:
    parts = ["visual", "patch_embed", "proj"] + parts[2:]
  head, rest = parts[0], parts[1:]
  if head == "lm_head":
    return ".".join(parts)
  if layout == "hub":
    prefix = {"visual": ["visual"], "language_model": ["model"]}[head]
  elif layout == "memory":
    prefix = ["model", head]
  else:
    raise ValueError(f"layout must be 'hub' or 'memory', got {layout!r}")
  return ".".join(prefix + rest)


def to_hub_name(name: str) -> str:
  """Normalise an in-memory transformers tensor name to the hub layout (hub names pass unchanged)."""
  name = re.sub(r"^model\.language_model\.", "model.", name)
  return re.sub(r"^model\.visual\.", "visual.", name)


class _Entry:
  """One base parameter: its variable, the HF tensor name and shape, and the layout conversions."""

  def __init__(self, path: tuple, var: nnx.Variable, cfg: Qwen2VLConfig):
    leaf = path[-1]
    self.var = var
    hf_leaf = "weight" if leaf in ("kernel", "embedding") else leaf
    self.name = module_name(path[:-1], "hub") + "." + hf_leaf
    self.memory_name = module_name(path[:-1], "memory") + "." + hf_leaf
    shape = tuple(var.get_value().shape)
    v = cfg.vision
    if path[:2] == ("visual", "patch_embed"):
      conv = (v.embed_dim, v.in_channels, v.temporal_patch_size, v.patch_size, v.patch_size)
      self.hf_shape = conv
      self.from_hf: Callable = lambda w: w.reshape(conv[0], -1).T
      self.to_hf: Callable = lambda k: k.T.reshape(conv)
    elif leaf == "kernel":
      self.hf_shape = shape[::-1]
      self.from_hf = self.to_hf = lambda w: w.T
    else:
      self.hf_shape = shape
      self.from_hf = self.to_hf = lambda w: w


def _entries(model: Qwen2VL, which=BASE_PARAMS) -> dict[str, _Entry]:
  out = {}
  for path, var in nnx.to_flat_state(nnx.state(model, which)):
    entry = _Entry(path, var, model.cfg)
    out[entry.name] = entry
  return out


def _weight_files(path: str) -> list[str]:
  index = os.path.join(path, INDEX_FILE)
  if os.path.isfile(index):
    with open(index) as f:
      weight_map = json.load(f)["weight_map"]
    files = sorted(set(weight_map.values()))
    absent = [fn for fn in files if not os.path.isfile(os.path.join(path, fn))]
    if absent:
      raise FileNotFoundError(f"{index} names shard files that do not exist: {absent}")
    return [os.path.join(path, fn) for fn in files]
  single = os.path.join(path, SINGLE_FILE)
  if os.path.isfile(single):
    return [single]
  shards = sorted(fn for fn in os.listdir(path) if fn.endswith(".safetensors"))
  if not shards:
    raise FileNotFoundError(f"{path}: no {SINGLE_FILE}, {INDEX_FILE} or *.safetensors (pickled checkpoints such "
                            f"as pytorch_model.bin are not read)")
  return [os.path.join(path, fn) for fn in shards]


def _tensor_shapes(files: list[str]) -> dict[str, tuple[str, tuple[int, ...]]]:
  """hub name -> (file, shape), from the headers only."""
  out = {}
  for fn in files:
    with safe_open(fn, framework="numpy") as f:
      for name in f.keys():
        out[to_hub_name(name)] = (fn, tuple(f.get_slice(name).get_shape()))
  return out


def load_pretrained(path: str, *, dtype: str = "float32", param_dtype: str = "float32",
                    attention: str = "xla", decode_kernels: str = "auto",
                    prefill_kernels: str = "xla", batched_decode_attention: str = "auto"
                    ) -> tuple[Qwen2VL, Qwen2VLConfig]:
  """Builds `Qwen2VL` from a local HF checkpoint directory. Any missing / unexpected / wrong-shape tensor -> one
  ValueError listing all of them. `attention`: `Qwen2VLConfig.attention` ("xla" | "cudnn"); `decode_kernels`:
  `Qwen2VLConfig.decode_kernels` ("auto" | "xla" | "pallas" | "pallas_attention"); `prefill_kernels`:
  `Qwen2VLConfig.prefill_kernels` ("xla" | "mosaic"); `batched_decode_attention`:
  `Qwen2VLConfig.batched_decode_attention` ("auto" | "xla" | "pallas")."""
  cfg = Qwen2VLConfig.from_pretrained_dir(path, dtype=dtype, param_dtype=param_dtype).replace(
      attention=attention, decode_kernels=decode_kernels, prefill_kernels=prefill_kernels,
      batched_decode_attention=batched_decode_attention)
  model = nnx.eval_shape(lambda: Qwen2VL(cfg, rngs=nnx.Rngs(0)))  # no memory until tensors arrive
  entries = _entries(model)
  found = _tensor_shapes(_weight_files(path))
  if cfg.tie_word_embeddings:
    found.pop("lm_head.weight", None)  # a tied copy some exporters write; the embedding is the source of truth
  missing = sorted(set(entries) - set(found))
  unexpected = sorted(set(found) - set(entries))
  wrong = sorted(f"{n}: file {found[n][1]}, expected {entries[n].hf_shape}" for n in set(entries) & set(found)
                 if found[n][1] != entries[n].hf_shape)
  if missing or unexpected or wrong:
    lines = [f"checkpoint {path!r} does not match the Qwen2-VL config in its config.json:"]
    for title, items in (("missing tensors", missing), ("unexpected tensors", unexpected), ("wrong shapes", wrong)):
      if items:
        lines.append(f"  {title} ({len(items)}): " + ", ".join(items))
    raise ValueError("\n".join(lines))
  wdtype = cfg.weight_dtype
  by_file: dict[str, list[str]] = {}
  for name in entries:
    by_file.setdefault(found[name][0], []).append(name)
  for fn, names in by_file.items():
    with safe_open(fn, framework="numpy") as f:
      stored = {to_hub_name(k): k for k in f.keys()}
      for name in names:
        entry = entries[name]
        entry.var.set_value(jnp.asarray(entry.from_hf(f.get_tensor(stored[name])), wdtype))
  return model, cfg


def hf_tensors(model: Qwen2VL, which=BASE_PARAMS, layout: str = "hub") -> Iterator[tuple[str, np.ndarray]]:
  """(transformers name, torch-layout numpy tensor) for the base parameters selected by the nnx filter `which`,
  one at a time."""
  for name, entry in sorted(_entries(model, which).items()):
    yield entry.memory_name if layout == "memory" else name, _to_np(entry)


def _to_np(entry: _Entry) -> np.ndarray:
  return np.ascontiguousarray(entry.to_hf(np.asarray(jax.device_get(entry.var.get_value()))))


def save_pretrained(model: Qwen2VL, path: str, *, max_shard_bytes: int = 4 << 30) -> None:
  """Writes config.json + safetensors (hub layout, sharded with an index above `max_shard_bytes`) that
  `transformers.Qwen2VLForConditionalGeneration.from_pretrained(path)` loads. LoRA adapters are not saved:
  merge them first (`lora.merge_lora`) or export them with `lora.export_peft`."""
  cfg = model.cfg
  os.makedirs(path, exist_ok=True)
  hf = cfg.to_hf()
  hf.architectures = ["Qwen2VLForConditionalGeneration"]
  hf.dtype = cfg.param_dtype
  hf.save_pretrained(path)
  from transformers import GenerationConfig  # lazy, as in config.to_hf
  GenerationConfig(bos_token_id=cfg.bos_token_id, eos_token_id=list(cfg.eos_token_ids),
                   pad_token_id=cfg.pad_token_id).save_pretrained(path)
  entries = _entries(model)
  names = sorted(entries)
  shards: list[list[str]] = [[]]
  size = 0
  for name in names:
    v = entries[name].var.get_value()
    nbytes = int(np.prod(v.shape)) * v.dtype.itemsize
    if shards[-1] and size + nbytes > max_shard_bytes:
      shards.append([])
      size = 0
    shards[-1].append(name)
    size += nbytes
  for fn in os.listdir(path):  # stale weights of an earlier save would be read alongside the new ones
    if fn.endswith(".safetensors") or fn == INDEX_FILE:
      os.remove(os.path.join(path, fn))
  if len(shards) == 1:
    save_file({n: _to_np(entries[n]) for n in names}, os.path.join(path, SINGLE_FILE), metadata={"format": "pt"})
    return
  weight_map, total = {}, 0
  for i, shard in enumerate(shards):
    fn = f"model-{i + 1:05d}-of-{len(shards):05d}.safetensors"
    tensors = {n: _to_np(entries[n]) for n in shard}
    total += sum(t.nbytes for t in tensors.values())
    save_file(tensors, os.path.join(path, fn), metadata={"format": "pt"})
    weight_map.update({n: fn for n in shard})
  with open(os.path.join(path, INDEX_FILE), "w") as f:
    json.dump({"metadata": {"total_size": total}, "weight_map": weight_map}, f, indent=2)
