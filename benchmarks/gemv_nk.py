"""Batch 1's decode MLP with its weights as (N, K): does `decode_kernels.gemv_nk` stream them faster than XLA?

In the 2B's batch-1 decode step (H200, session 60's profile) the MLP is four XLA kernels a layer: the gate/up
GEMV on two rows (15.9 us, 72% of the HBM peak for its 55 MB), SwiGLU on row 0 padded to two rows (1.4), the
down projection as a split-K GEMM (9.6: 1536 output columns are too few programs unsplit) and its split-K sum
(1.2): 28.1 us against 17.2 at the peak. With the weights stored (N, K), as PyTorch keeps a Linear's, every output
row is one contiguous run of K: `gemv_nk` gives each program a few whole rows (gate/up + SwiGLU in one kernel,
down without split-K), so one kernel a projection and no pass after either.

Timed here, per form, as a chain over `--layers` distinct layers' weights (more than the 50 MB L2 holds, as in the
step), every kernel's device time by CUPTI (jax's Mosaic GPU profiler), median of `--iterations` calls:
  xla      the step's form today: (2, D) rows into gate / up, SwiGLU on row 0 padded to two rows, the down GEMM on
           them, row 0 to float32 (the next norm's one partial)
  nk       gemv_nk(h, (gate^T, up^T)) then gemv_nk(act, (down^T,)) in float32, for each (bn, chunk, warps)
Printed: us a layer for the MLP (the sum of its kernels, the chain's add included), each projection's kernel,
and its share of the HBM peak; outputs checked against a float32 numpy reference.

  python benchmarks/gemv_nk.py                    # GPU: the 2B's MLP (1536 -> 8960 -> 1536)
  python benchmarks/gemv_nk.py --hidden 3584 --intermediate 18944   # the 7B's
"""

from __future__ import annotations

import argparse
import collections
import functools
import itertools
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from latency import DEVICE_PEAKS  # noqa: E402
from prefill_gemm import kernel_times  # noqa: E402

from endovla_jax.model import decode_kernels  # noqa: E402

F32 = jnp.float32


def xla_mlp(h_d, gate_kn, up_kn, down_kn):
  """The decode step's MLP as XLA runs it with XLA_MLP_ROWS="two_in" (single_row_matmul's two rows for down)."""
  h2 = jnp.zeros((2, h_d.shape[0]), h_d.dtype).at[0].set(h_d)
  act = jax.nn.silu(h2 @ gate_kn)[:1] * (h2 @ up_kn)[:1]
  return (jnp.pad(act, ((0, 1), (0, 0))) @ down_kn)[0].astype(F32)


def nk_mlp(h_d, gate_nk, up_nk, down_nk, *, up_cfg, down_cfg):
  act = decode_kernels.gemv_nk(h_d, (gate_nk, up_nk), **up_cfg)
  out = decode_kernels.gemv_nk(act, (down_nk,), out_dtype=F32, **down_cfg)
  return out if out.ndim == 1 else jnp.sum(out, axis=0)  # split K: the step's norm sums the partials


def chain(mlp, h_d, layers):
  """Each layer's MLP on the last one's output (h + y), so no call can be skipped or reordered."""
  for ws in layers:
    h_d = (h_d.astype(F32) + mlp(h_d, *ws)).astype(h_d.dtype)
  return h_d


def reference(h_d, gate_kn, up_kn, down_kn) -> np.ndarray:
  h = np.asarray(h_d, np.float32)
  g, u = h @ np.asarray(gate_kn, np.float32), h @ np.asarray(up_kn, np.float32)
  return (g / (1 + np.exp(-g)) * u) @ np.asarray(down_kn, np.float32)


def per_layer(times: list[tuple[str, float]], layers: int) -> dict[str, float]:
  """us a layer per kernel name, summed over the call and divided by layers (the chain's add included: XLA may
  fuse it into the form's last kernel, as the step fuses the split-K sum with what follows)."""
  out = collections.defaultdict(float)
  for name, ms in times:
    out[name] += ms * 1e3 / layers
  return dict(out)


def configs(text: str) -> list[dict]:
  """"BNxCHUNKxWARPS[xSPLITS],..." -> gemv_nk keyword sets (SPLITS: down's K ranges, default 1)."""
  return [dict(decode_kernels.nk_blocks(item)) for item in text.split(",")]


def config_label(cfg: dict) -> str:
  return "x".join(map(str, cfg.values()))


def main(argv=None) -> None:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--hidden", type=int, default=1536)
  p.add_argument("--intermediate", type=int, default=8960)
  p.add_argument("--up", default="1x1024x1,1x512x1,1x256x1,2x1024x1,1x1024x2,2x1024x2,4x1024x2",
                  help="gate/up configs BNxCHUNKxWARPS")
  p.add_argument("--down", default="1x1024x1,1x1024x1x2,1x2048x1x2,2x1024x1x2,1x2048x1,2x2048x1,1x512x1x4",
                 help="down configs BNxCHUNKxWARPS[xSPLITS]")
  p.add_argument("--pairs", default="all", help="'all' (every up x down) or 'diagonal' (the i-th with the i-th)")
  p.add_argument("--layers", type=int, default=8, help="distinct layers' weights per timed call (> L2 in all)")
  p.add_argument("--iterations", type=int, default=10)
  p.add_argument("--best-out", default=None, help="a JSON file for the best up / down configs (latency.py --nk-up)")
  args = p.parse_args(argv)
  d, f = args.hidden, args.intermediate
  kind, on_gpu = jax.devices()[0].device_kind, jax.default_backend() == "gpu"
  peak = next((bw for key, (bw, _) in DEVICE_PEAKS.items() if key in kind), DEVICE_PEAKS["H100"][0])
  print(f"device: {kind}; MLP {d} -> {f} -> {d}, {args.layers} layers a call; jax {jax.__version__}", flush=True)
  bf16 = jnp.bfloat16
  keys = iter(jax.random.split(jax.random.key(0), 1 + 3 * args.layers))
  h = jax.random.normal(next(keys), (d,), bf16)
  layers_kn = [tuple((jax.random.normal(next(keys), shape, F32) * shape[0] ** -0.5).astype(bf16)
                     for shape in ((d, f), (d, f), (f, d))) for _ in range(args.layers)]
  layers_nk = [tuple(w.T.copy() for w in ws) for ws in layers_kn]  # materialised (N, K) arrays
  jax.block_until_ready(layers_nk)
  ref = reference(h, *layers_kn[0])
  scale = float(np.max(np.abs(ref)))
  up_bytes, down_bytes = 2 * d * f * 2, f * d * 2
  forms = [("xla", xla_mlp, layers_kn)]
  ups, downs = configs(args.up), configs(args.down)
  pairs = zip(ups, downs) if args.pairs == "diagonal" else itertools.product(ups, downs)
  for up_cfg, down_cfg in pairs:
    label = f"nk up {config_label(up_cfg)} down {config_label(down_cfg)}"
    forms.append((label, functools.partial(nk_mlp, up_cfg=up_cfg, down_cfg=down_cfg), layers_nk))
  rows = []
  for label, mlp, layers in forms:
    try:
      err = float(np.max(np.abs(np.asarray(jax.jit(mlp)(h, *layers[0])) - ref))) / scale
      timed = jax.jit(functools.partial(chain, mlp))
      times = kernel_times(timed, (h, layers), args.iterations) if on_gpu else jax.block_until_ready(timed(h, layers))
    except Exception as e:  # noqa: BLE001 - a config that fails is a row, not the end of the run
      rows.append((label, None, {}, f"{type(e).__name__}: {str(e)[:80]}"))
      print(f"{label}: FAILED {type(e).__name__}: {str(e)[:300]}", flush=True)
      continue
    kernels = per_layer(times, args.layers) if on_gpu else {}  # off a GPU: the values only
    total = sum(kernels.values())
    rows.append((label, total or None, kernels, f"{err:.1e}"))
    print(f"{label}: {total:.2f} us a layer ({', '.join(f'{k} {v:.2f}' for k, v in kernels.items())}); "
          f"max rel err {err:.1e}", flush=True)
  print(f"\n| form ({kind}) | MLP us a layer | HBM share | kernels (us a layer) | max err / max abs |")
  print("|---|---:|---:|---|---|")
  for label, total, kernels, err in rows:
    share = "-" if not total else f"{(up_bytes + down_bytes) / (total * 1e-6) / peak:.0%}"
    cells = "; ".join(f"{k} {v:.2f}" for k, v in kernels.items()) or "-"
    print(f"| {label} | {'-' if total is None else f'{total:.2f}'} | {share} | {cells} | {err} |")
  nk_rows = [r for r in rows if r[1] and r[0].startswith("nk")]
  if nk_rows:  # each projection's best config by its own kernel's time (the two kernels have their own names)
    best = {}
    for part, kernel in (("up", "decode_gemv_nk_swiglu"), ("down", "decode_gemv_nk")):
      label, _, kernels, _ = min(nk_rows, key=lambda r: r[2].get(kernel, float("inf")))
      best[part] = label.split(f"{part} ")[1].split()[0]
      print(f"best {part}: {best[part]} ({kernels.get(kernel, float('nan')):.2f} us, "
            f"{(up_bytes if part == 'up' else down_bytes) / (kernels.get(kernel, float('nan')) * 1e-6) / peak:.0%} "
            "of the HBM peak)")
    print(f"xla {rows[0][1] or float('nan'):.2f} us a layer; floor {(up_bytes + down_bytes) / peak * 1e6:.2f} us "
          "at the HBM peak")
    if args.best_out:
      with open(args.best_out, "w") as fh:
        json.dump(best, fh)


if __name__ == "__main__":
  os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
  main()
