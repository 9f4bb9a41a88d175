"""Where `decode_kernels.attention_block` spends its time inside a real decode step (GPU).

The block runs a layer's input norm + q/k/v, attend, o_proj and post-attention norm as one kernel whose programs
wait for one another between the phases. Each program stamps the GPU's nanosecond timer at the points of
`decode_kernels.BLOCK_STAMPS` (start; q/k/v's product summed, then stored and arrived; attend may start, has its
q/k/v, is done; o_proj may start, has the attention chunks combined, is done) in decode steps of the random 2B
model from a prefilled cache (XLA's MLP streaming its weights between the blocks, as in the sampler). Printed
per variant, relative to the block's first program start, medians over the layers (the first layer, after the
embedding and not an MLP, left out) of the first, median and last program to reach each point, and how long each
phase takes between them; each variant's stamps are saved (.npy, us) with a plot of one layer's programs (.png).

  python benchmarks/block_phases.py                                 # GPU: 2B, the block with XLA's MLP
  python benchmarks/block_phases.py --variants block,block+rows1
  python benchmarks/block_phases.py --tiny                          # CPU smoke test (interpreter: no timer)
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings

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


def relative_us(stamps_nlpk: np.ndarray) -> np.ndarray:
  """Stamps (steps, layers, programs, points) as us after each block's first program start; NaN where a program
  has no item at that point (its stamp is 0)."""
  raw = stamps_nlpk.astype(np.int64)
  start = raw[..., 0].min(axis=-1)[..., None, None]
  rel = ((raw - start) % (1 << 32)).astype(np.float64) / 1e3  # low 32 bits: wraps every ~4.3 s
  rel[raw == 0] = np.nan
  return rel


def phase_table(rel_nlpk: np.ndarray) -> list[tuple[str, float, float, float]]:
  """(point, first, median, last program) medians over the steps' layers 1..L-1 (`relative_us`)."""
  rel = rel_nlpk[:, 1:].reshape(-1, *rel_nlpk.shape[2:])
  rows = []
  with warnings.catch_warnings():
    warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN points (the interpreter, or no program there)
    for k, point in enumerate(dk.BLOCK_STAMPS):
      rows.append((point, float(np.median(np.nanmin(rel[:, :, k], axis=1))),
                   float(np.median(np.nanmedian(rel[:, :, k], axis=1))),
                   float(np.median(np.nanmax(rel[:, :, k], axis=1)))))
  return rows


def plot_programs(rel_lpk: np.ndarray, title: str, path: str) -> None:
  """One step's middle layer: every program's stamps (x: us after the block's start, y: program), so the
  phases, their spread over the programs and the hand-overs can be seen."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  layer = rel_lpk.shape[0] // 2
  fig, ax = plt.subplots(figsize=(10, 5))
  for k, point in enumerate(dk.BLOCK_STAMPS):
    ax.scatter(rel_lpk[layer, :, k], np.arange(rel_lpk.shape[1]), s=3, label=point)
  ax.set(xlabel="us after the block's first program starts", ylabel="program", title=f"{title}, layer {layer}")
  ax.legend(markerscale=4, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  plt.close(fig)


def main(argv: list[str] | None = None) -> None:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--sizes", default="2b")
  ap.add_argument("--tiny", action="store_true")
  ap.add_argument("--variants", default="block",
                  help="decode_kernels switches joined by + (block is added where missing)")
  ap.add_argument("--steps", type=int, default=3, help="decode steps per call (the first is left out)")
  ap.add_argument("--calls", type=int, default=5)
  ap.add_argument("--out", default=os.environ.get("OUT", "/tmp"),
                  help="where each variant's stamps (.npy, us) and a plot of one layer's programs (.png) go")
  args = ap.parse_args(argv)
  os.makedirs(args.out, exist_ok=True)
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
      rel = relative_us(np.stack(calls))  # (calls x steps, layers, programs, points)
      rows = phase_table(rel)
      name = f"block_phases_{size}_{'+'.join(flags)}"
      np.save(os.path.join(args.out, name + ".npy"), rel.astype(np.float32))
      plot_programs(rel[-1], f"[{size}] {'+'.join(flags)}", os.path.join(args.out, name + ".png"))
      print(f"\n### [{size}] {'+'.join(flags)}: attention block phases (us after its first program starts; "
            f"medians over layers 1-{cfg.text.num_layers - 1}, {len(calls)} steps)\n")
      print("| point | first program | median program | last program | phase (median program, since the "
            "previous point) |")
      print("|---|---:|---:|---:|---:|")
      previous = 0.0
      for point, first, median, last in rows:
        print(f"| {point} | {first:.2f} | {median:.2f} | {last:.2f} | {median - previous:.2f} |")
        previous = median if np.isfinite(median) else previous
      print(f"(stamps and a plot of one layer's programs: {os.path.join(args.out, name)}.npy / .png)", flush=True)


if __name__ == "__main__":
  main()
