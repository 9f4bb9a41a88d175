"""Can a Mosaic GPU GEMV stream the batch-1 decode step's MLP weights closer to HBM bandwidth than XLA's?

In the 2B's decode step XLA runs gate/up (one Triton fusion over both weights) and down at 71-78% of an H100's
HBM bandwidth and ~69% of an H200's (RESULTS.md, sessions 36 and 38); at 85% the H200's 1 x 20 call would lose
~2.6 ms (27.3 -> ~29.3 frames/s). Session 11's Triton GEMV reached 57%. This prototype (not used by the model)
runs y = x @ W for one or two rows as a wgmma with the operands swapped: a (tile_k, tile_n) tile of the (K, N)
weight, read by TMA into swizzled SMEM, is wgmma's A operand transposed (`plgpu.transpose_ref`: the output
columns are its M), and x^T, zero-padded to 64 columns (the narrowest B that Mosaic's layouts accept here), is B.
Each program owns tile_n output columns and pipelines its K steps (`plgpu.emit_pipeline`, `stages` in flight);
"swiglu" reads gate and up tiles into two accumulators and writes silu(gate) * up.

Each form is timed over `--layers` distinct weights per call (more than the 50 MB L2 holds, as in the step), run
`--passes` times in the call (session 48: with one pass XLA's gate/up took ~70 us, 17% of an H200's HBM peak,
a call's fixed cost over too few GEMVs; with 8 passes 49% of an H100's, against ~71% inside the decode step), in
us per GEMV and share of the HBM peak, and compared with XLA's `x @ W` (max abs difference). Mosaic GPU's
interpreter cannot run a transposed wgmma operand (jax 0.10), so off a GPU `--lower-only` only checks that every
config lowers for CUDA.

  python benchmarks/gemv_mosaic.py                          # GPU: 2B gate/up (SwiGLU) and down, a sweep of tiles
  python benchmarks/gemv_mosaic.py --lower-only             # any machine
"""

from __future__ import annotations

import argparse
import functools
import itertools
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import mosaic_gpu as plgpu

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from decode_step import median_seconds  # noqa: E402
from latency import DEVICE_PEAKS  # noqa: E402
from endovla_jax.model.prefill_kernels import swiglu_tanh, swizzled  # noqa: E402

X_COLS = 64  # x^T's columns in SMEM: 128-byte rows (narrower B operands fail Mosaic's layout inference here)


def mosaic_gemv(x_rk: jax.Array, w_kn: jax.Array, up_kn: jax.Array | None = None, *, tile_n: int = 128,
                tile_k: int = 64, stages: int = 4, splits: int = 1) -> jax.Array:
  """(R, N) = x @ w for R <= X_COLS rows, or silu(x @ w) * (x @ up) when `up_kn` is given. `splits` > 1 (not
  with up): K in that many chunks, one program each, their f32 partials summed by XLA (for narrow N)."""
  (r, k), n = x_rk.shape, w_kn.shape[1]
  dtype = w_kn.dtype
  if r > X_COLS or k % (tile_k * splits) or n % tile_n or tile_n % 64 or (splits > 1 and up_kn is not None):
    raise ValueError(f"mosaic_gemv: x {x_rk.shape}, w {w_kn.shape}, splits={splits}: rows <= {X_COLS}, K a "
                     f"multiple of tile_k={tile_k} x splits, N of tile_n={tile_n} (a multiple of 64), no split "
                     "with up")
  out_dtype = jnp.float32 if splits > 1 else dtype
  k_steps = k // tile_k // splits
  xt_kc = jnp.zeros((k, X_COLS), dtype).at[:, :r].set(x_rk.T.astype(dtype))
  weights = (w_kn,) if up_kn is None else (w_kn, up_kn)

  def body(xt_gmem, *refs):
    w_gmems, out_gmem = refs[:-1], refs[-1]
    n0 = lax.axis_index("n") * tile_n
    split = lax.axis_index("split")

    @functools.partial(pl.run_scoped, accs=[plgpu.ACC((tile_n, X_COLS), jnp.float32) for _ in weights],
                       out_smem=plgpu.SMEM((tile_n, X_COLS), out_dtype, transforms=swizzled(X_COLS, out_dtype)))
    def scope(accs, out_smem):
      def step(_, xt_smem, *w_smems):
        for acc, w_smem in zip(accs, w_smems):
          plgpu.wgmma(acc, plgpu.transpose_ref(w_smem, (1, 0)), xt_smem)
        plgpu.wgmma_wait(0)

      w_spec = plgpu.BlockSpec((tile_k, tile_n), lambda kk: (kk, 0), transforms=swizzled(tile_n, dtype))
      rows_k = pl.ds(split * k_steps * tile_k, k_steps * tile_k)
      plgpu.emit_pipeline(
          step, grid=(k_steps,), max_concurrent_steps=stages,
          in_specs=[plgpu.BlockSpec((tile_k, X_COLS), lambda kk: (kk, 0), transforms=swizzled(X_COLS, dtype))]
          + [w_spec] * len(weights),
      )(xt_gmem.at[rows_k], *(w.at[rows_k, pl.ds(n0, tile_n)] for w in w_gmems))
      y = accs[0][...]
      if len(accs) == 2:
        y = swiglu_tanh(y, accs[1][...])
      out_smem[...] = y.astype(out_dtype)
      plgpu.commit_smem()
      plgpu.copy_smem_to_gmem(out_smem, out_gmem.at[split, pl.ds(n0, tile_n)])
      plgpu.wait_smem_to_gmem(0)

  kernel = plgpu.kernel(body, out_type=jax.ShapeDtypeStruct((splits, n, X_COLS), out_dtype),
                        grid=(n // tile_n, splits), grid_names=("n", "split"),
                        compiler_params=plgpu.CompilerParams(lowering_semantics=plgpu.LoweringSemantics.Warpgroup,
                                                             approx_math=True))
  return jnp.sum(kernel(xt_kc, *weights)[:, :, :r], axis=0).T.astype(dtype)


def xla_form(x_rk, w_kn, up_kn=None):
  if up_kn is None:
    return x_rk @ w_kn
  return (jax.nn.silu((x_rk @ w_kn).astype(jnp.float32)) * (x_rk @ up_kn).astype(jnp.float32)).astype(x_rk.dtype)


def over_layers(fn, passes, x_rk, layers):
  """fn over each layer's weights in turn, `passes` times (separate arrays: a slice of one stacked array would be
  copied out for the custom call); the output's row means feed the next input, so no call is skipped."""
  for ws in layers * passes:
    y = fn(x_rk, *ws)
    x_rk = x_rk + jnp.mean(y.astype(jnp.float32), axis=-1, keepdims=True).astype(x_rk.dtype)
  return x_rk


def main(argv=None) -> None:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--rows", type=int, default=2, help="rows of x (the step's MLP takes two: XLA_MLP_ROWS)")
  p.add_argument("--hidden", type=int, default=1536)
  p.add_argument("--intermediate", type=int, default=8960)
  p.add_argument("--tile-n", default="64,128")
  p.add_argument("--tile-k", default="64")
  p.add_argument("--stages", default="3,4,6", help="(6 fits the SMEM only at tile_n 64)")
  p.add_argument("--down-splits", default="1,7,14",
                 help="K splits for down (dividing its 140 steps of 64: 1536 columns are few programs unsplit)")
  p.add_argument("--layers", type=int, default=8, help="distinct weights per timed call (> L2 in all)")
  p.add_argument("--passes", type=int, default=8, help="passes over the layers per timed call")
  p.add_argument("--repeats", type=int, default=10)
  p.add_argument("--lower-only", action="store_true", help="only lower every config for CUDA (any machine)")
  args = p.parse_args(argv)
  d, f = args.hidden, args.intermediate
  parts = {"gate_up": (d, f, True), "down": (f, d, False)}
  tiles = list(itertools.product(*(map(int, s.split(",")) for s in (args.tile_n, args.tile_k, args.stages))))

  def configs(swiglu: bool) -> list[tuple[int, int, int, int]]:
    return [t + (sp,) for t in tiles for sp in ((1,) if swiglu else tuple(map(int, args.down_splits.split(","))))]

  bf16 = jnp.bfloat16
  if args.lower_only:
    for name, (k, n, swiglu) in parts.items():
      for tn, tk, st, sp in configs(swiglu):
        x = jax.ShapeDtypeStruct((args.rows, k), bf16)
        w = jax.ShapeDtypeStruct((k, n), bf16)
        fn = jax.jit(functools.partial(mosaic_gemv, tile_n=tn, tile_k=tk, stages=st, splits=sp))
        label = f"{name} tile_n={tn} tile_k={tk} stages={st} splits={sp}"
        try:
          fn.trace(x, w, w if swiglu else None).lower(lowering_platforms=("cuda",))
          print(f"{label}: lowers")
        except Exception as e:  # noqa: BLE001 - a config that does not lower is a line, not the end of the run
          print(f"{label}: {type(e).__name__}: {str(e)[:100]}")
    return
  kind = jax.devices()[0].device_kind
  peak = next((bandwidth for key, (bandwidth, _) in DEVICE_PEAKS.items() if key in kind), None)  # bytes/s
  print(f"device: {kind}")
  rows = []
  keys = iter(jax.random.split(jax.random.key(0), 2 * (1 + args.layers)))
  for name, (k, n, swiglu) in parts.items():
    x = jax.random.normal(next(keys), (args.rows, k), bf16)
    layers = [tuple((jax.random.normal(key, (k, n), jnp.float32) * k ** -0.5).astype(bf16)
                    for key in jax.random.split(next(keys), 2 if swiglu else 1)) for _ in range(args.layers)]
    weight_bytes = len(layers[0]) * k * n * 2
    ref = np.asarray(jax.jit(xla_form)(x, *layers[0]), np.float32)
    forms = [("xla", xla_form)] + [(f"mosaic n{tn} k{tk} s{st}" + (f" split{sp}" if sp > 1 else ""),
                                     functools.partial(mosaic_gemv, tile_n=tn, tile_k=tk, stages=st, splits=sp))
                                    for tn, tk, st, sp in configs(swiglu)]
    for label, fn in forms:
      try:
        out = np.asarray(jax.jit(fn)(x, *layers[0]), np.float32)
        timed = jax.jit(functools.partial(over_layers, fn, args.passes))
        sec = median_seconds(lambda: timed(x, layers), args.repeats) / (args.layers * args.passes)
      except Exception as e:  # noqa: BLE001
        rows.append((name, label, None, None, f"{type(e).__name__}: {str(e)[:60]}"))
        continue
      share = None if peak is None else weight_bytes / sec / peak
      rows.append((name, label, sec * 1e6, share, f"{float(np.max(np.abs(out - ref))):.2e}"))
      print(f"{name} {label}: {sec * 1e6:.2f} us", flush=True)
  print(f"\n| GEMV ({args.rows} rows) | form | us | share of HBM peak | max abs diff vs xla |")
  print("|---|---|---:|---:|---|")
  for name, label, us, share, diff in rows:
    print(f"| {name} | {label} | {'-' if us is None else f'{us:.2f}'} | "
          f"{'-' if share is None else f'{share:.0%}'} | {diff} |")


if __name__ == "__main__":
  os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
  main()
