"""The `tiny` preset as a real checkpoint directory: random weights, the small project tokenizer and a
preprocessor config, written once and loaded back exactly like a downloaded Qwen2-VL (config.json +
model.safetensors + tokenizer files + preprocessor_config.json), so every code path is the real one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

from flax import nnx

from endovla_jax.model import config as C
from endovla_jax.model.hf_io import save_pretrained
from endovla_jax.model.qwen2vl import Qwen2VL
from endovla_jax.model.tokenizer import TINY_IMAGE_CONFIG, TINY_VOCAB_SIZE, save_tiny_processor, save_tiny_tokenizer

# Bump when the tiny architecture, tokenizer or initialisation changes: cached checkpoints are keyed by it.
TINY_VERSION = 3


# The tiny decoder is 32-dim per head: with Qwen's default theta the h/w rotary bands turn by <0.1 rad per image
# row/column (the ViT's 16-dim heads: 1 rad, then 0.01), too little for a model trained from scratch in minutes to
# tell where things are. Small thetas and more bands for h and w give it usable spatial resolution over an 8x8
# (16x16 in the ViT) grid: same architecture, other config values.
TINY_ROPE_THETA = 10.0
TINY_VISION_ROPE_THETA = 100.0
TINY_MROPE_SECTION = (2, 7, 7)


def build_tiny_checkpoint(path: str | os.PathLike, *, seed: int = 0, num_layers: int = 2,
                          max_pixels: int | None = None) -> Path:
  """Writes a random-initialised tiny Qwen2-VL checkpoint directory at `path` and returns it."""
  path = Path(path)
  path.mkdir(parents=True, exist_ok=True)
  save_tiny_tokenizer(path)
  image_config = TINY_IMAGE_CONFIG if max_pixels is None else dataclasses.replace(TINY_IMAGE_CONFIG,
                                                                                   max_pixels=max_pixels)
  save_tiny_processor(path, image_config)
  from transformers import AutoTokenizer
  vocab = AutoTokenizer.from_pretrained(str(path), local_files_only=True).get_vocab()  # ids as a user sees them
  eos = tuple(vocab[t] for t in ("<|im_end|>", "<|endoftext|>"))
  cfg = C.tiny(TINY_VOCAB_SIZE, image_token_id=vocab["<|image_pad|>"], video_token_id=vocab["<|video_pad|>"],
               vision_start_token_id=vocab["<|vision_start|>"], vision_end_token_id=vocab["<|vision_end|>"],
               eos_token_ids=eos, pad_token_id=vocab["<|endoftext|>"], bos_token_id=None, num_layers=num_layers,
               rope_theta=TINY_ROPE_THETA, mrope_section=TINY_MROPE_SECTION)
  cfg = cfg.replace(vision=dataclasses.replace(cfg.vision, rope_theta=TINY_VISION_ROPE_THETA))
  save_pretrained(Qwen2VL(cfg, rngs=nnx.Rngs(seed)), str(path))
  return path


def ensure_tiny_checkpoint(cache_dir: str | os.PathLike, *, seed: int = 0, num_layers: int = 2,
                           max_pixels: int | None = None) -> Path:
  """The cached tiny checkpoint for these settings, built atomically on first use."""
  key = json.dumps({"v": TINY_VERSION, "seed": seed, "layers": num_layers, "max_pixels": max_pixels},
                   sort_keys=True)
  target = Path(cache_dir) / f"tiny-{hashlib.sha1(key.encode()).hexdigest()[:10]}"
  if (target / "config.json").exists():
    return target
  target.parent.mkdir(parents=True, exist_ok=True)
  tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=".tmp-tiny-"))
  try:
    build_tiny_checkpoint(tmp, seed=seed, num_layers=num_layers, max_pixels=max_pixels)
    os.replace(tmp, target)  # atomic: a concurrent builder either wins or finds the finished directory
  except OSError:
    if not (target / "config.json").exists():
      raise
  finally:
    shutil.rmtree(tmp, ignore_errors=True)
  return target
