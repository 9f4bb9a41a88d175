"""The vision tower's attention core at the sampler's shapes: is cuDNN's flash attention faster with head_dim
padded from 80 to a tile-friendly 96 or 128?

Background (RESULTS.md, session 7 profile, H100, 2B batch 64 x 20): the 60 flash-attention calls of a generate
call take 31.6 ms, ~240 TFLOP/s; the ViT's 32 layers hold almost all of those FLOPs (64 frames x 16 heads x
784 x 784 patches at head_dim 80). Zero columns in q, k and v change no score (q . k over the real 80 dims) and
give zero output columns (sliced off); the softmax scale stays 1/sqrt(80). Each form is timed as a chain of
`--layers` attention calls per jitted call (output fed back as the next query), reports useful TFLOP/s (at the
real head_dim) and its max abs difference from fp32 XLA attention on the same inputs.

  python benchmarks/vit_attention.py                          # 64 and 1 frames of 784 patches, 16 heads x 80
  python benchmarks/vit_attention.py --images 16 --patches 1024
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np


def attention(q, k, v, form: str):
  """(I, P, H, K) self-attention, no mask. Forms: xla (fp32 scores and softmax), cudnn, cudnn_pad<N>."""
  hd = q.shape[-1]
  if form == "xla":
    scores = jnp.einsum("iphk,iqhk->ihpq", q, k).astype(jnp.float32) * hd ** -0.5
    probs = jax.nn.softmax(scores, axis=-1).astype(v.dtype)
    return jnp.einsum("ihpq,iqhk->iphk", probs, v)
  if form == "cudnn":
    return jax.nn.dot_product_attention(q, k, v, implementation="cudnn")
  if form.startswith("cudnn_pad"):
    width = int(form[len("cudnn_pad"):])
    pad = lambda x: jnp.pad(x, ((0, 0), (0, 0), (0, 0), (0, width - hd)))  # noqa: E731
    out = jax.nn.dot_product_attention(pad(q), pad(k), pad(v), scale=hd ** -0.5, implementation="cudnn")
    return out[..., :hd]
  raise ValueError(f"unknown form {form!r}")


def chain_fn(form: str, layers: int):
  def run(q, k, v):
    for _ in range(layers):
      q = attention(q, k, v, form)
    return q
  return jax.jit(run)


def median_seconds(fn, args, repeats: int) -> float:
  jax.block_until_ready(fn(*args))
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - t0)
  return statistics.median(times)


def main(argv=None) -> None:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--images", default="64,1", help="comma-separated frame counts")
  p.add_argument("--patches", type=int, default=784, help="patches per frame (400x400 -> 28 x 28)")
  p.add_argument("--heads", type=int, default=16)
  p.add_argument("--head-dim", type=int, default=80)
  p.add_argument("--forms", default="xla,cudnn,cudnn_pad96,cudnn_pad128")
  p.add_argument("--layers", type=int, default=8, help="attention calls chained per timed call")
  p.add_argument("--repeats", type=int, default=10)
  args = p.parse_args(argv)
  print(f"device: {jax.devices()[0].device_kind}")
  rows = []
  for images in (int(s) for s in args.images.split(",")):
    shape = (images, args.patches, args.heads, args.head_dim)
    q, k, v = (jax.random.normal(jax.random.key(i), shape, jnp.bfloat16) for i in range(3))
    reference = np.asarray(attention(q.astype(jnp.float32), k.astype(jnp.float32), v.astype(jnp.float32), "xla"))
    flops = 4 * images * args.heads * args.patches ** 2 * args.head_dim * args.layers
    for form in args.forms.split(","):
      try:
        err = float(np.max(np.abs(np.asarray(jax.jit(attention, static_argnums=3)(q, k, v, form), np.float32)
                                  - reference)))
        sec = median_seconds(chain_fn(form, args.layers), (q, k, v), args.repeats)
      except Exception as e:  # noqa: BLE001 - a form this card/cuDNN cannot run is a row, not the end of the run
        rows.append((images, form, None, None, f"{type(e).__name__}: {str(e)[:60]}"))
        continue
      rows.append((images, form, sec / args.layers * 1e3, flops / sec / 1e12, f"{err:.2e}"))
      print(f"{images} x {args.patches} {form}: {rows[-1][2]:.3f} ms per call", flush=True)
  print("\n| images | patches | heads x dim | form | ms per attention | TFLOP/s (useful) | max abs err vs fp32 |")
  print("|---:|---:|---|---|---:|---:|---|")
  for images, form, ms, tflops, err in rows:
    ms_s = "-" if ms is None else f"{ms:.3f}"
    tf_s = "-" if tflops is None else f"{tflops:.0f}"
    print(f"| {images} | {args.patches} | {args.heads} x {args.head_dim} | {form} | {ms_s} | {tf_s} | {err} |")


if __name__ == "__main__":
  main()
