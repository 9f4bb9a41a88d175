"""Do Mosaic GPU GEMMs run the prefill's GEMMs as fast as XLA's (cuBLAS), and what would a fused epilogue save?

Batch 64's prefill spends ~45 ms of a ~292 ms 2B call in elementwise passes over GEMM outputs that cuBLAS
epilogues cannot take (RESULTS.md, session 7 profile): quick_gelu after the ViT's fc1 ([50176, 5120], 365 us a
layer) and silu(gate) * up after the decoder's gate/up GEMM ([20928, 8960], 361 us). XLA's Triton GEMMs fuse them
but run slower overall (183 vs 207 frames/s, session 8). A Pallas Mosaic GPU GEMM (TMA, wgmma, warp-specialized)
could apply them to its accumulator before the store, if its GEMM keeps up with cuBLAS. This script decides that
first step, per GEMM of the prefill at the sampler's shapes (2B, 400x400 frame, I_b prompt):

  xla        the model's form, `act(x @ w + b)` jitted: every kernel's device time (CUPTI), the GEMM's and the rest
  mosaic     jax's own Hopper GEMM (`jax.experimental.pallas.ops.gpu.hopper_matmul_mgpu`, plain `x @ w`) over a
             small sweep of its tile configs, rows zero-padded to its tile (outside the timing), checked against XLA
  own        endovla_jax's `prefill_kernels.fused_matmul` (rows as they are where a multiple of 8, as the model
             calls it), plain (against jax's GEMM at the same tiles) and, where
             the model applies an activation, with bias and activation in its epilogue (own_fused, against XLA's
             whole form; SwiGLU reads gate and up as two weights, split from [gate | up] outside the timing), with
             its tiles chained into one pipeline a program (the default; not with a bias staged in SMEM, the
             default, but with "gmem-bias": read from GMEM in the epilogue) or "unchained"

The table: the best Mosaic GEMM against XLA's GEMM kernel, what a Mosaic GEMM with the activation fused would take
at best (its GEMM time; the output it writes is narrower for swiglu) against the whole XLA form, then
`fused_matmul`'s plain and fused times, the fused one against the whole XLA form. Needs a Hopper GPU (CUPTI
through jax's Mosaic GPU profiler).

  python benchmarks/prefill_gemm.py                        # batch 64 and 1, every GEMM of the 2B
  python benchmarks/prefill_gemm.py --frames 64 --gemms vit_fc1,text_gate_up
  python benchmarks/prefill_gemm.py --frames 64 --gemms vit_fc1,text_gate_up --sweep none   # fused_matmul only
  python benchmarks/prefill_gemm.py --frames 64 --gemms text_qkv_7b,text_gate_up_7b,text_down_7b
  python benchmarks/prefill_gemm.py --rows 64 --gemms text_gate_up,text_down --own-tiles 64x128x64x4,64x128x64x4u
                                                           # the batch-64 decode step's GEMMs (weight-bound: GB/s)
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import re
import statistics

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class Gemm:
  name: str
  tower: str       # "vit" (rows = frames x 784 patches) or "text" (rows = frames x 327 prompt tokens)
  k: int
  n: int
  act: str         # what the model applies to x @ w (+ b): none, quick_gelu, swiglu (n = gate and up columns)
  bias: bool


# Qwen2-VL-2B: ViT width 1280 (MLP 5120, q/k/v 3 x 1280), decoder width 1536 (MLP 8960, q 1536 + k/v 2 x 256).
# The 7B has the same ViT; its decoder is 3584 wide (MLP 18944, q 3584 + k/v 2 x 512): the text_*_7b rows.
GEMMS = {g.name: g for g in (
    Gemm("vit_qkv", "vit", 1280, 3840, "none", True),
    Gemm("vit_proj", "vit", 1280, 1280, "none", True),
    Gemm("vit_fc1", "vit", 1280, 5120, "quick_gelu", True),
    Gemm("vit_fc2", "vit", 5120, 1280, "none", True),
    Gemm("text_qkv", "text", 1536, 2048, "none", True),
    Gemm("text_gate_up", "text", 1536, 17920, "swiglu", False),
    Gemm("text_down", "text", 8960, 1536, "none", False),
    Gemm("text_qkv_7b", "text", 3584, 4608, "none", True),
    Gemm("text_gate_up_7b", "text", 3584, 37888, "swiglu", False),
    Gemm("text_down_7b", "text", 18944, 3584, "none", False),
)}
DEFAULT_GEMMS = [name for name in GEMMS if not name.endswith("_7b")]
ROWS_PER_FRAME = {"vit": 784, "text": 327}


def model_form(g: Gemm):
  """The model's computation after the GEMM (vision.quick_gelu; the decoder's SwiGLU of [gate | up])."""
  def f(x, w, b):
    y = x @ w
    if g.bias:
      y = y + b
    if g.act == "quick_gelu":
      return y * jax.nn.sigmoid(1.702 * y)
    if g.act == "swiglu":
      gate, up = jnp.split(y, 2, axis=-1)
      return jax.nn.silu(gate) * up
    return y
  return jax.jit(f)


def kernel_times(fn, args, iterations: int) -> list[tuple[str, float]] | None:
  """[(kernel name, median ms)] of one call of `fn`, from CUPTI over `iterations` calls (None: no CUPTI here)."""
  from jax.experimental.mosaic.gpu import profiler
  _, timings = profiler.measure(fn, aggregate=False, iterations=iterations)(*args)
  if timings is None:
    return None
  if iterations == 1:
    timings = [timings]
  return [(name, statistics.median(t[i][1] for t in timings)) for i, (name, _) in enumerate(timings[0])]


def mosaic_configs(sweep: str):
  """jax's Hopper GEMM configs to try (none for sweep="none")."""
  if sweep == "none":
    return
  from jax.experimental.pallas.ops.gpu import hopper_matmul_mgpu as hm
  dims = hm.MatmulDimension
  grid = [(128, 128, 64, 4, dims.N, 8, dims.N), (128, 128, 64, 4, dims.M, 8, dims.N),
          (128, 128, 64, 4, dims.N, 4, dims.M), (128, 256, 64, 3, dims.N, 8, dims.M),
          (128, 64, 64, 5, dims.N, 8, dims.N), (64, 128, 64, 6, dims.N, 8, dims.N)]
  if sweep == "wide":
    grid = list(itertools.product((64, 128), (64, 128, 256), (64,), (3, 4, 5), (dims.M, dims.N), (4, 8, 16),
                                  (dims.M, dims.N)))
  for tm, tn, tk, steps, minor, width, wg in grid:
    yield hm, hm.TuningConfig(tile_m=tm, tile_n=tn, tile_k=tk, max_concurrent_steps=steps, grid_minor_dim=minor,
                              grid_tile_width=width, wg_dimension=wg)


def cta_rows(config) -> int:
  """Rows of one program's output tile (two warpgroups stacked along M double it)."""
  return config.tile_m * (2 if config.wg_dimension.name == "M" else 1)


def time_gemm(g: Gemm, m: int, sweep: str, iterations: int, keys, own_tiles: list[dict]) -> dict:
  x = jax.random.normal(next(keys), (m, g.k), jnp.bfloat16)
  w = (jax.random.normal(next(keys), (g.k, g.n)) * g.k ** -0.5).astype(jnp.bfloat16)
  b = (jax.random.normal(next(keys), (g.n,)) * 0.1).astype(jnp.bfloat16)
  flops = 2 * m * g.k * g.n
  out_n = g.n // 2 if g.act == "swiglu" else g.n
  hbm_bytes = 2 * (g.k * g.n + m * g.k + m * out_n)  # bf16 weights, input and output, each moved once
  row = dict(gemm=g.name, shape=f"{m} x {g.k} -> {g.n}", act=g.act, flops=flops, hbm_bytes=hbm_bytes)

  # XLA: the model's form, kernel by kernel (GEMM = the longest kernel, the rest = everything else).
  xla = kernel_times(model_form(g), (x, w, b), iterations)
  if xla is None:
    raise RuntimeError("CUPTI gave no timings: this script needs jax's Mosaic GPU runtime on an NVIDIA GPU")
  gemm_name, gemm_ms = max(xla, key=lambda kt: kt[1])
  row.update(xla_total_us=sum(t for _, t in xla) * 1e3, xla_gemm_us=gemm_ms * 1e3, xla_kernels=len(xla),
             xla_gemm_kernel=gemm_name[:40])
  plain_ref = np.asarray(jax.jit(lambda x, w: x @ w)(x, w), np.float32)

  best = None
  for hm, config in mosaic_configs(sweep):
    pad = -m % cta_rows(config)
    xp = jnp.pad(x, ((0, pad), (0, 0)))
    label = (f"tm{config.tile_m} tn{config.tile_n} tk{config.tile_k} s{config.max_concurrent_steps} "
             f"wg{config.wg_dimension} minor{config.grid_minor_dim}x{config.grid_tile_width}")
    try:
      fn = jax.jit(lambda xp, w, config=config: hm.matmul(xp, w, None, config=config))
      out = np.asarray(fn(xp, w)[:m], np.float32)
      err = float(np.max(np.abs(out - plain_ref)) / (np.max(np.abs(plain_ref)) + 1e-9))
      times = kernel_times(fn, (xp, w), iterations)
      us = sum(t for _, t in times) * 1e3
    except Exception as e:  # noqa: BLE001 - a config this card or this jax cannot run is reported, not fatal
      print(f"  {g.name} {m} rows mosaic {label}: {type(e).__name__}: {str(e)[:160]}", flush=True)
      continue
    print(f"  {g.name} {m} rows mosaic {label}: {us:.1f} us (rel err {err:.1e})", flush=True)
    if err < 2e-2 and (best is None or us < best[0]):
      best = (us, label, err)
  if best is not None:
    row.update(mosaic_us=best[0], mosaic_config=best[1], mosaic_err=best[2])
  row.update(time_own(g, x, w, b, m, iterations, own_tiles))
  print(f"{g.name} {m} rows: xla {row['xla_total_us']:.1f} us ({row['xla_kernels']} kernels, GEMM "
        f"{row['xla_gemm_us']:.1f}), best mosaic {'-' if best is None else f'{best[0]:.1f}'} us", flush=True)
  return row


OWN_TILES = [dict(tile_m=128, tile_n=128, tile_k=64, stages=4),
             dict(tile_m=128, tile_n=128, tile_k=64, stages=4, bias_via_smem=False),
             dict(tile_m=128, tile_n=128, tile_k=64, stages=4, chain_tiles=False),
             dict(tile_m=128, tile_n=128, tile_k=64, stages=3, chain_tiles=False)]


def parse_own_tiles(text: str) -> list[dict]:
  """'64x128x64x4,64x128x64x4u,64x128x64x4k8,128x80x64x4n,...' (tile_m x tile_n x tile_k x stages each; then "u":
  tiles not chained, "k<S>": K in S splits, the plain GEMM's f32 partial products summed by XLA, "n": the weight as
  (N, K), `fused_matmul(weights_nk=True)`, transposed outside the timing) -> fused_matmul tile settings."""
  found = []
  for spec in text.split(","):
    match = re.fullmatch(r"(\d+)x(\d+)x(\d+)x(\d+)(u?)(?:k(\d+))?(u?)(n?)", spec)
    if match is None:
      raise ValueError(f"--own-tiles {spec!r}: expected tile_m x tile_n x tile_k x stages, e.g. 64x128x64x4 "
                       "(and 'u' after it for tiles not chained, 'k8' for K in 8 splits, 'n' for (N, K) weights)")
    tm, tn, tk, stages, unchained, splits, unchained_after, nk = match.groups()
    found.append(dict(tile_m=int(tm), tile_n=int(tn), tile_k=int(tk), stages=int(stages))
                 | ({"chain_tiles": False} if unchained or unchained_after else {})
                 | ({"k_splits": int(splits)} if splits else {}) | ({"weights_nk": True} if nk else {}))
  return found


def time_own(g: Gemm, x, w, b, m: int, iterations: int, own_tiles: list[dict]) -> dict:
  """endovla_jax's `prefill_kernels.fused_matmul`: the plain GEMM (against jax's, same tiles) and, for a GEMM
  with an activation, the GEMM with bias and activation in its epilogue (against XLA's whole form)."""
  from endovla_jax.model import prefill_kernels as PK
  ref = {"own": np.asarray(jax.jit(lambda x, w: x @ w)(x, w), np.float32),
         "own_fused": np.asarray(model_form(g)(x, w, b), np.float32)}
  found = {}
  for kw in own_tiles:
    kw = dict(kw)
    nk = kw.pop("weights_nk", False)
    tiles = PK.GemmTiles(**kw)
    xp = jnp.pad(x, ((0, PK.row_padding(m, tiles.tile_m)), (0, 0)))
    # With K splits the f32 partial products are summed (and rounded) by XLA, as the model would: that kernel counts.
    forms = {"own": (lambda xp, w, b, t=tiles: PK.fused_matmul(xp, w, tiles=t, weights_nk=nk).sum(0).astype(xp.dtype)
                     if t.k_splits > 1 else PK.fused_matmul(xp, w, tiles=t, weights_nk=nk), (xp, w.T if nk else w, b))}
    if g.act == "swiglu":  # w is [gate | up]: the two halves as their own arrays, split outside the timing
      halves = (w[:, :g.n // 2], w[:, g.n // 2:])
      forms["own_fused"] = (lambda xp, gate, up, t=tiles: PK.fused_matmul(xp, gate, up_kn=up, epilogue="swiglu",
                                                                          tiles=t), (xp, *halves))
    elif g.act != "none":
      forms["own_fused"] = (lambda xp, w, b, t=tiles: PK.fused_matmul(xp, w, b if g.bias else None,
                                                                      epilogue=g.act, tiles=t), (xp, w, b))
    for form, (f, args) in forms.items():
      label = (f"{form} tm{tiles.tile_m} tn{tiles.tile_n} tk{tiles.tile_k} s{tiles.stages}"
               f"{'' if tiles.chain_tiles else ' unchained'}{'' if tiles.bias_via_smem else ' gmem-bias'}"
               f"{f' k-splits {tiles.k_splits}' if tiles.k_splits > 1 else ''}{' (N, K) weights' if nk else ''}")
      try:
        fn = jax.jit(f)
        out = np.asarray(fn(*args)[:m], np.float32)
        err = float(np.max(np.abs(out - ref[form])) / (np.max(np.abs(ref[form])) + 1e-9))
        us = sum(t for _, t in kernel_times(fn, args, iterations)) * 1e3
      except Exception as e:  # noqa: BLE001 - reported, not fatal (a tile setting over SMEM, a lowering gap)
        print(f"  {g.name} {label}: {type(e).__name__}: {str(e)[:200]}", flush=True)
        continue
      print(f"  {g.name} {label}: {us:.1f} us (rel err {err:.1e} vs XLA)", flush=True)
      if err < 2e-2 and (f"{form}_us" not in found or us < found[f"{form}_us"]):
        found.update({f"{form}_us": us, f"{form}_config": label})
  return found


def best_us(r: dict) -> float:
  """The fastest of the forms that compute the model's whole output (XLA's, fused_matmul's with its epilogue, or
  a plain GEMM where the model applies nothing after it)."""
  whole = [r["xla_total_us"], r.get("own_fused_us")]
  if r["act"] == "none":
    whole += [r.get("mosaic_us"), r.get("own_us")]
  return min(us for us in whole if us is not None)


def us_cell(us: float | None) -> str:
  return "-" if us is None else f"{us:.1f}"


def main(argv=None) -> None:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--frames", default="64,1", help="comma list: frames per call (rows = frames x 784 or x 327)")
  p.add_argument("--gemms", default=",".join(DEFAULT_GEMMS),
                 help=f"comma list of {', '.join(GEMMS)} (default: the 2B's)")
  p.add_argument("--sweep", default="small", choices=("small", "wide", "none"),
                 help="jax's Hopper GEMM configs to try (none: only fused_matmul against XLA)")
  p.add_argument("--rows", default=None,
                 help="comma list: rows per call as they are (e.g. 64: a batch-64 decode step), instead of --frames")
  p.add_argument("--own-tiles", default=None,
                 help="comma list of fused_matmul tiles, tile_m x tile_n x tile_k x stages, 'u' after one: its tiles "
                      "not chained (default: four settings at 128 x 128 x 64, chained or not, bias from SMEM or GMEM)")
  p.add_argument("--iterations", type=int, default=10, help="calls timed per form (median per kernel)")
  args = p.parse_args(argv)
  try:
    own_tiles = OWN_TILES if args.own_tiles is None else parse_own_tiles(args.own_tiles)
  except ValueError as e:
    p.error(str(e))
  unknown = set(args.gemms.split(",")) - set(GEMMS)
  if unknown:
    p.error(f"--gemms: unknown {sorted(unknown)}; expected some of {sorted(GEMMS)}")
  dev = jax.devices()[0]
  print(f"device: {dev.device_kind} ({dev.platform}); jax {jax.__version__}")
  keys = iter(jax.random.split(jax.random.key(0), 1024))
  names = args.gemms.split(",")
  if args.rows:
    calls = [(GEMMS[name], int(m)) for m in args.rows.split(",") for name in names]
  else:
    calls = [(GEMMS[name], int(f) * ROWS_PER_FRAME[GEMMS[name].tower]) for f in args.frames.split(",")
             for name in names]
  rows = [time_gemm(g, m, args.sweep, args.iterations, keys, own_tiles) for g, m in calls]

  print(f"\n### Prefill GEMMs on {dev.device_kind}: XLA (the model's form) vs jax's Mosaic GPU Hopper GEMM (bf16, "
        "device time by CUPTI, median of --iterations)\n")
  print("| GEMM | rows x K -> N | act | XLA us (kernels) | XLA GEMM us | its TFLOP/s | XLA GEMM kernel | best Mosaic "
        "GEMM us | its TFLOP/s | Mosaic / XLA GEMM | fused-epilogue bound / XLA form | Mosaic config | fused_matmul "
        "GEMM us | fused_matmul with the activation us | that / XLA form | best of all: GB/s of HBM |")
  print("|---|---|---|---:|---:|---:|---|---:|---:|---:|---:|---|---:|---:|---:|---:|")
  for r in rows:
    tflops = lambda us, r=r: r["flops"] / (us * 1e-6) / 1e12  # noqa: E731
    mos = r.get("mosaic_us")
    mosaic = ("-",) * 4 if mos is None else (
        f"{mos:.1f}", f"{tflops(mos):.0f}", f"{mos / r['xla_gemm_us']:.2f}",
        "-" if r["act"] == "none" else f"{mos / r['xla_total_us']:.2f}")
    fused = r.get("own_fused_us")
    fused_ratio = "-" if fused is None else f"{fused / r['xla_total_us']:.2f}"
    print(f"| {r['gemm']} | {r['shape']} | {r['act']} | {r['xla_total_us']:.1f} ({r['xla_kernels']}) | "
          f"{r['xla_gemm_us']:.1f} | {tflops(r['xla_gemm_us']):.0f} | {r['xla_gemm_kernel']} | "
          f"{' | '.join(mosaic)} | {r.get('mosaic_config', '-')} | {us_cell(r.get('own_us'))} | "
          f"{us_cell(r.get('own_fused_us'))} | {fused_ratio} | {r['hbm_bytes'] / (best_us(r) * 1e-6) / 1e9:.0f} |")


if __name__ == "__main__":
  main()
