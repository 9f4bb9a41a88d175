"""Where `decode_kernels.attention_block` spends its time inside a real decode step (GPU).

The block runs a layer's input norm + q/k/v, attend, o_proj and post-attention norm as one kernel whose programs
wait for one another between the phases. Each program stamps the GPU's nanosecond timer at the points of
`decode_kernels.BLOCK_STAMPS` (start; q/k/v's product summed, then stored and arrived; attend may start, has its
q/k/v, is done; o_proj may start, has the attention chunks combined, is done) in decode steps of the random 2B
model from a prefilled cache (XLA's MLP streaming its weights between the blocks, as in the sampler). Printed
per variant, relative to the block's first program start, medians over the layers (the first layer, after the
embedding and not an MLP, left out) of the first, median and last program to reach each point, and how long each
phase takes between them.

  python benchmarks/block_phases.py                                 # GPU: 2B, the block with XLA's MLP
  python benchmarks/block_phases.py --variants block,block+rows1
  python benchmarks/block_phases.py --tiny                          # CPU smoke test (interpreter: no timer)
"""

from __future__ import annotations

import argparse
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import decode_step as DS  # noqa: E402
import latency as L  # noqa: E402

from endovla_jax.model import decode_kernels as dk  # noqa: E402
from endovla_jax.model.qwen2vl import graph_def, random_model  # noqa: E402


def stamped_steps(graphdef, steps: int):
  """`steps` greedy decode steps (unrolled) from slot PROMPT -> (cache, per step a list of per-layer stamps)."""
  @jax.jit
  def run(state, cache, tok):
    m = nnx.merge(graphdef, state)
    ones = jnp.ones((1, 1), jnp.int32)
    per_step = []
    for i in range(steps):
      with dk.block_stamps() as stamps:
        h, cache = m.decode(m.embed(tok), ones, kv_cache=cache, cache_index=DS.PROMPT + i)
      tok = jnp.argmax(m.logits(h[:, 0]), -1).astype(jnp.int32)[:, None]
      per_step.append(jnp.stack(stamps))
    return cache, per_step
  return run


def phase_table(stamps_lpk: np.ndarray) -> list[tuple[str, float, float, float]]:
  """(point, first, median, last program in us after the layer's first start) medians over layers 1..L-1; a
  wait's stamp is 0 in a program with no item to wait for (left out)."""
  raw = stamps_lpk.astype(np.int64)
  start = raw[:, :, 0].min(axis=1, keepdims=True)
  rel = ((raw - start[:, :, None]) % (1 << 32)).astype(np.float64)  # low 32 bits: wraps every ~4.3 s
  rel[raw == 0] = np.nan
  rows = []
  for k, point in enumerate(dk.BLOCK_STAMPS):
    per_layer = rel[1:, :, k] / 1e3
    rows.append((point, float(np.median(np.nanmin(per_layer, axis=1))),
                 float(np.median(np.nanmedian(per_layer, axis=1))), float(np.median(np.nanmax(per_layer, axis=1)))))
  return rows


def main(argv: list[str] | None = None) -> None:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--sizes", default="2b")
  ap.add_argument("--tiny", action="store_true")
  ap.add_argument("--variants", default="block",
                  help="decode_kernels switches joined by + (block is added where missing)")
  ap.add_argument("--steps", type=int, default=3, help="decode steps per call (the first is left out)")
  ap.add_argument("--calls", type=int, default=5)
  args = ap.parse_args(argv)
  dev = jax.devices()[0]
  print(f"device: {getattr(dev, 'device_kind', dev)}; jax {jax.__version__}; block programs {dk.block_programs()}")
  for size, cfg in L.model_configs(args.sizes.split(","), args.tiny).items():
    model = nnx.split(random_model(cfg))
    cache, tok = DS.prefilled(model, cfg, DS.PROMPT)
    gd = graph_def(cfg.replace(decode_kernels="pallas_attention"))
    for variant in args.variants.split(","):
      flags = sorted(set(variant.split("+")) | {"block"})
      with dk.switched(*flags):
        run = stamped_steps(gd, args.steps)
        jax.block_until_ready(run(model[1], cache, tok))
        calls = [np.asarray(s) for _ in range(args.calls) for s in run(model[1], cache, tok)[1][1:]]
      rows = phase_table(np.concatenate(calls))  # (calls x steps x layers, programs, stamps)
      print(f"\n### [{size}] {'+'.join(flags)}: attention block phases (us after its first program starts; "
            f"medians over layers 1-{cfg.text.num_layers - 1}, {len(calls)} steps)\n")
      print("| point | first program | median program | last program | phase (median program, since the "
            "previous point) |")
      print("|---|---:|---:|---:|---:|")
      previous = 0.0
      for point, first, median, last in rows:
        print(f"| {point} | {first:.2f} | {median:.2f} | {last:.2f} | {median - previous:.2f} |")
        previous = median if np.isfinite(median) else previous
      print(flush=True)


if __name__ == "__main__":
  main()
