"""Batch-1 decode projections: which way of writing x (1, D) @ W (D, N) runs at memory bandwidth on the GPU.

Background (RESULTS.md, session 6 profile): at batch 1 XLA's dot strength reduction rewrites the decoder's q/k/v/o
projections (one operand a vector, operands under 1e7 elements) into a broadcast multiply that materialises the
whole D x N product in HBM, then a separate column reduction: ~3x the bytes of a GEMV and two kernels. This
script times candidate formulations of the same product on one card, checks they agree, and says for each
whether the optimised HLO still holds the materialised multiply:
  plain        x @ W (strength-reduced by XLA; the model's form before session 7)
  rows2        x padded to two rows (a zero row): not a vector, so it stays a dot; row 0 taken
  rows2_opaque the same with the padded operand behind an optimization barrier (no simplification across it)
  (these three are `endovla_jax.model.layers.single_row_matmul`, chosen by Qwen2VLConfig.single_row_matmul)
  transposed   W stored (N, D), x contracted over W's minor dim: a row reduction if it is still strength-reduced
  stacked      rows2 with the layers' weights passed as one (layers, D, N) array, layer i taken by a static index:
               one jit argument instead of `layers`. Whether XLA feeds the slice to the GEMM in place or copies
               it out first (a (D, N) slice/fusion in the optimised HLO, and the time) says whether packing the
               model's ~730 weight arrays into a few stacks would cut the ~1.3 ms per-call jit dispatch for free.
Each is timed as a chain of `--layers` projections per call (like one decode step of a model), so launch costs
and the per-kernel gaps count as in the decoder.

  python benchmarks/gemv_forms.py                          # 2B shapes: D=1536, N in 1536 (q, o), 256 (k, v)
  python benchmarks/gemv_forms.py --dims 3584:3584,3584:512 # 7B
"""

from __future__ import annotations

import argparse
import functools
import os
import re
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from endovla_jax.model.config import SINGLE_ROW_MATMULS  # noqa: E402
from endovla_jax.model.layers import single_row_matmul  # noqa: E402


def transposed(x_1d, w_nd):
  return jnp.einsum("bd,nd->bn", x_1d, w_nd)


# plain / rows2 / rows2_opaque are the model's own forms (Qwen2VLConfig.single_row_matmul).
FORMS = {form: functools.partial(single_row_matmul, form=form) for form in SINGLE_ROW_MATMULS}
FORMS["transposed"] = transposed
FORMS["stacked"] = FORMS["rows2"]


def chain_fn(form, layers: int):
  """`layers` dependent projections (output fed back through a fixed D x N -> D map so shapes chain)."""
  def run(x_1d, ws, back_nd):
    for i in range(layers):
      w = ws[i]  # a list (one argument per layer) or, for `stacked`, a static slice of one array
      y_1n = FORMS[form](x_1d, w)
      # N -> D, the same for every form and kept a GEMM, so that only the form under test can be strength-reduced
      # (session 7's first run used a plain back map: every form then showed a materialised product).
      x_1d = single_row_matmul(y_1n, back_nd, "rows2").astype(x_1d.dtype)
    return x_1d
  return jax.jit(run)


def main(argv=None) -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--dims", default="1536:1536,1536:256", help="comma list of D:N")
  ap.add_argument("--layers", type=int, default=28)
  ap.add_argument("--repeats", type=int, default=20)
  ap.add_argument("--forms", default=",".join(FORMS))
  args = ap.parse_args(argv)
  dev = jax.devices()[0]
  print(f"{getattr(dev, 'device_kind', dev)}; jax {jax.__version__}")
  rows = []
  for spec in args.dims.split(","):
    d, n = (int(v) for v in spec.split(":"))
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((1, d)), jnp.bfloat16)
    ws_dn = [jnp.asarray(rng.standard_normal((d, n)) / np.sqrt(d), jnp.bfloat16) for _ in range(args.layers)]
    back = jnp.asarray(rng.standard_normal((n, d)) / np.sqrt(n), jnp.bfloat16)
    ref = None
    for form in args.forms.split(","):
      ws = ([w.T.copy() for w in ws_dn] if form == "transposed" else jnp.stack(ws_dn) if form == "stacked"
            else ws_dn)
      fn = chain_fn(form, args.layers)
      hlo = fn.lower(x, ws, back).compile().as_text()
      # The strength-reduced form: a (D, N)-shaped multiply fusion feeding a reduce.
      materialised = bool(re.search(rf"bf16\[({d},{n}|{n},{d})\]\S* multiply\(", hlo))
      # A weight copied out before its GEMM: an instruction that produces a (D, N) array from a slice / fusion (or
      # a slice fused into a Triton GEMM, which reads in place: the time column decides).
      copied = bool(re.search(rf"bf16\[{d},{n}\]\S* (slice|fusion|copy)\(", hlo))
      out = jax.block_until_ready(fn(x, ws, back))
      ref = out if ref is None else ref
      err = float(jnp.max(jnp.abs(out.astype(jnp.float32) - ref.astype(jnp.float32))))
      times = []
      for _ in range(args.repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(x, ws, back))
        times.append(time.perf_counter() - t0)
      sec = statistics.median(times)
      dispatch = []  # host time until the call returns (the device runs on): the per-argument cost shows here
      for _ in range(args.repeats):
        t0 = time.perf_counter()
        pending = fn(x, ws, back)
        dispatch.append(time.perf_counter() - t0)
        jax.block_until_ready(pending)
      floor = args.layers * (d * n + n * d) * 2 / 3.35e12  # both matrices read once, H100 bandwidth
      rows.append((f"{d}x{n}", form, sec / args.layers * 1e6, floor / args.layers * 1e6, materialised, copied,
                   statistics.median(dispatch) * 1e6, err))
      print(rows[-1], flush=True)
  print(f"\n### Batch-1 projection forms, {args.layers} chained per call ({getattr(dev, 'device_kind', dev)})\n")
  print("| D x N | form | us per projection (+ the N x D map back) | H100 floor us | product materialised | "
        "(D, N) slice/copy in HLO | host us until return | max abs diff vs plain |")
  print("|---|---|---:|---:|---|---|---:|---:|")
  yes = lambda flag: "yes" if flag else "no"
  for shape, form, us, floor_us, mat, copied, host_us, err in rows:
    print(f"| {shape} | {form} | {us:.2f} | {floor_us:.2f} | {yes(mat)} | {yes(copied)} | {host_us:.0f} | {err:.3g} |")


if __name__ == "__main__":
  main()
