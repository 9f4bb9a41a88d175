"""The batched decode step's attention over the KV cache alone: XLA's form against `decode_kernels.attend_rows`.

In the 2B's batch-64 decode step XLA attends with two batched GEMMs and 3-4 softmax kernels a layer, ~16 us of
the 76 us a layer and step takes (RESULTS.md, session 48's profile), where reading the layer's K and V once takes
~5 us (22.7 MB at 4.8 TB/s). `Qwen2VLConfig.batched_decode_attention="pallas"` runs `attend_rows` instead. Here
each form attends one query token a row over `--layers` distinct layers' caches per call (more than the L2
holds, as in the step): XLA's form on one array per layer (the Sampler's default cache), the kernel on the same
with each of `--splits` slot splits (flash-decoding: more programs than B x KV heads), with the default splits
combined in the kernel (`attend_rows_update` with counts: its max abs diff checks the last split's reads of the
others' sums on the GPU), and on one stacked (L, B, S, m, head_dim) cache (layer i read in place). Printed: us per layer (best of `--rounds`, each form timed in
turn), the share of the HBM peak that reading each layer's K and V once would take, and the max abs difference of
the layers' summed outputs from float32 attention.

  python benchmarks/decode_attention.py                  # GPU: 2B and 7B head shapes, batch 64 and 16
  python benchmarks/decode_attention.py --tiny           # CPU smoke test (Pallas' interpreter)
"""

from __future__ import annotations

import argparse
import os
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from decode_step import median_seconds  # noqa: E402
from latency import DEVICE_PEAKS  # noqa: E402
from endovla_jax.model import decode_kernels as dk  # noqa: E402
from endovla_jax.model.layers import dot_product_attention  # noqa: E402

HEADS = {"2b": (12, 2, 128), "7b": (28, 4, 128), "tiny": (4, 2, 16)}  # query heads, KV heads, head_dim


def case_inputs(size: str, batch: int, slots: int, layers: int, dtype):
  """Queries (B, n, hd), per-layer caches (L arrays (B, S, m, hd)), the same stacked, and the allowed slots
  (B, S): left padding of up to a quarter of the slots, the last 5% not yet written."""
  n, m, hd = HEADS[size]
  keys = iter(jax.random.split(jax.random.key(0), 2 * layers + 2))
  q = jax.random.normal(next(keys), (batch, n, hd), jnp.float32).astype(dtype)
  ks = [jax.random.normal(next(keys), (batch, slots, m, hd), jnp.float32).astype(dtype) for _ in range(layers)]
  vs = [jax.random.normal(next(keys), (batch, slots, m, hd), jnp.float32).astype(dtype) for _ in range(layers)]
  pad = jax.random.randint(next(keys), (batch, 1), 0, slots // 4)
  slot = jnp.arange(slots)[None]
  allowed = (slot >= pad) & (slot < slots - slots // 20)
  return q, ks, vs, (jnp.stack(ks), jnp.stack(vs)), allowed


def forms(q, ks, vs, stacked, allowed, splits):
  """name -> a jitted call that attends over every layer (the outputs summed, so none is dropped)."""
  layers = len(ks)

  @jax.jit
  def xla(q, ks, vs, allowed):
    return sum(dot_product_attention(q[:, None], k, v, allowed[:, None])[:, 0].astype(jnp.float32)
               for k, v in zip(ks, vs))

  def kernel(split):
    @jax.jit
    def call(q, ks, vs, allowed):
      return sum(dk.attend_rows(q, k, v, allowed, splits=split).astype(jnp.float32) for k, v in zip(ks, vs))
    return lambda: call(q, ks, vs, allowed)

  @jax.jit
  def kernel_stacked(q, k_stack, v_stack, allowed):
    return sum(dk.attend_rows(q, k_stack, v_stack, allowed, layer=i).astype(jnp.float32) for i in range(layers))

  chunks = ks[0].shape[1] // dk.ATTEND_CHUNK
  default = dk.attend_splits(ks[0].shape[0] * ks[0].shape[2], chunks)
  named = {"xla": lambda: xla(q, ks, vs, allowed)}
  for split in sorted({min(chunks, x) for x in splits} | {default}):
    named[f"attend_rows splits={split}{' (default)' if split == default else ''}"] = kernel(split)
  named[f"attend_rows stacked splits={default}"] = lambda: kernel_stacked(q, *stacked, allowed)

  @jax.jit
  def kernel_combines(q, ks, vs, allowed):  # the splits' sums combined in the kernel (decode_kernels.ROWS_COMBINE)
    counts, total = jnp.zeros((ks[0].shape[0] * ks[0].shape[2],), jnp.int32), 0
    for k, v in zip(ks, vs):
      out, _, _, counts = dk.attend_rows_update(q, k, v, allowed, counts=counts)
      total = total + out.astype(jnp.float32)
    return total

  if default > 1:
    named[f"attend_rows_update combining splits={default}"] = lambda: kernel_combines(q, ks, vs, allowed)
  return named


def main(argv=None) -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--sizes", default="2b,7b")
  ap.add_argument("--batches", default="64,16")
  ap.add_argument("--slots", type=int, default=dk.cache_length(346), help="cache length (whole chunks)")
  ap.add_argument("--layers", type=int, default=28, help="distinct layers' caches per timed call")
  ap.add_argument("--repeats", type=int, default=10)
  ap.add_argument("--splits", default="1,2,4,6,11", help="attend_rows' slot splits to time (plus the default)")
  ap.add_argument("--rounds", type=int, default=2, help="times each form this many times, in turn; the best kept")
  ap.add_argument("--tiny", action="store_true", help="tiny heads, 2 layers, float32 (CPU smoke test)")
  args = ap.parse_args(argv)
  if args.tiny:
    args.sizes, args.batches, args.slots, args.layers, args.repeats = "tiny", "3", 4 * dk.ATTEND_CHUNK, 2, 1
  dtype = jnp.float32 if args.tiny else jnp.bfloat16
  device = jax.devices()[0].device_kind
  peak = next((bandwidth for k, (bandwidth, _) in DEVICE_PEAKS.items() if k in device), None)  # bytes/s
  print(f"device: {device}; jax {jax.__version__}; cache {args.slots} slots, {args.layers} layers a call")
  rows = []
  for size in args.sizes.split(","):
    for batch in map(int, args.batches.split(",")):
      q, ks, vs, stacked, allowed = case_inputs(size, batch, args.slots, args.layers, dtype)
      f32 = lambda x: x.astype(jnp.float32)  # noqa: E731
      want = sum(dot_product_attention(f32(q)[:, None], f32(k), f32(v), allowed[:, None])[:, 0]
                 for k, v in zip(ks, vs))
      layer_bytes = 2 * ks[0].size * ks[0].dtype.itemsize
      named = forms(q, ks, vs, stacked, allowed, [int(x) for x in args.splits.split(",")])
      times = {name: [] for name in named}
      for _ in range(args.rounds):  # in turn, so a drift in clocks between forms shows as a spread
        for name, fn in named.items():
          times[name].append(median_seconds(fn, args.repeats) / args.layers * 1e6)
      for name, fn in named.items():
        us = min(times[name])
        diff = float(jnp.max(jnp.abs(fn() - want)))
        share = "-" if peak is None else f"{layer_bytes / (us * 1e-6) / peak:.0%}"
        rows.append((size, batch, name, us, share, diff))
        print(f"{size} B={batch} {name}: {' / '.join(f'{t:.2f}' for t in times[name])} us a layer", flush=True)
  print("\n| heads | batch | form | us a layer | cache read / HBM peak | max abs diff vs f32 |")
  print("|---|---:|---|---:|---:|---:|")
  for size, batch, name, us, share, diff in rows:
    print(f"| {size} | {batch} | {name} | {us:.2f} | {share} | {diff:.2e} |")


if __name__ == "__main__":
  main()
