"""Prefill GEMMs with their activation in the epilogue, as Pallas Mosaic GPU kernels (Hopper; experimental).

Why: at batch 64 the prefill runs quick_gelu after the ViT's fc1 and SwiGLU after the decoder's gate/up as
separate passes over the GEMM outputs (~22 ms of the ~292 ms 2B call); cuBLAS epilogues cannot take either, and
XLA's Triton GEMMs that fuse them lose overall. On an H200, jax's own Mosaic GPU Hopper GEMM ran these GEMMs within
3-9% of cuBLAS, so with the activation fused, fc1 would take at most 0.77 and gate/up 0.91 of XLA's GEMM + pass
(benchmarks/prefill_gemm.py; RESULTS.md, session 43). At batch 1 the Mosaic GEMMs lose (small M): not for there.

`fused_matmul(x, w, bias, epilogue=...)` = act(x @ w + bias) in one kernel. A memory warpgroup streams x and w
tiles into swizzled SMEM with TMA; two compute warpgroups each accumulate one (tile_m, tile_n) half of a
(tile_m, 2 tile_n) output tile with wgmma; the grid is persistent (one program per SM walking the output tiles),
and a program's tiles form one chained pipeline where they can (`GemmTiles.chain_tiles`: the next tile's loads
overlap this tile's epilogue; -3 to -4% on the SwiGLU GEMM, H100, session 44).
The epilogue adds the bias and applies the activation to the f32 accumulator, then stores through SMEM with TMA.
The activations go through one `tanh.approx.f32` per element (sigmoid(z) = (1 + tanh(z / 2)) / 2, approx math on):
the epilogue stalls the tensor cores (both compute warpgroups finish a tile together), and exp + an IEEE divide
take two special-function ops and several times the ALU work (H100, session 44: fc1 with that epilogue 1050 us,
plain 885). tanh.approx's error (~2^-11 relative) is below the bf16 rounding of the output at the output's scale.
Any row count that is a multiple of 8 (the TMA tiling) and at least tile_m: the last row tile starts tile_m rows
before the end instead of running past it, so it recomputes (and rewrites, with the same values) rows of the tile
before it; no padded copy of the input or sliced copy of the output (around the decoder's gate/up at batch 64 the
slice alone copies a 375 MB output every layer, more than the fused epilogue saves: session 44's first timing).
SwiGLU reads gate and up as two weights: each warpgroup accumulates tile_n / 2 columns of each (two accumulators,
the registers of one) and writes silu(gate) * up, so the (rows, 2 x hidden) product never reaches memory.
The rotary epilogue (`rotary_linear`, off: ROTARY_QKV) gives each warpgroup one head: it rotates the head's two
halves by cos/sin rows read from GMEM and stores each half through SMEM; its weights come as (N, K)
(`weights_nk`: the transposed wgmma operand), so that an 80-column head keeps the 128-byte swizzle.

Runs in Mosaic GPU's interpret mode on a CPU (`interpret=interpret_params()`, tests/test_prefill_kernels.py).
With `Qwen2VLConfig.prefill_kernels="mosaic"` the model runs the ViT's fc1 + quick_gelu and the decoder's gate/up +
SwiGLU through it (H100, session 44: alone 0.76 and 0.83 of XLA's GEMM + pass at batch 64; end to end 2B 64 x 20
+3-5% frames/s, 7B 64 x 20 none, first call +32-49 s; ~20 s of that was tracing and lowering the kernel once a layer,
once a shape since session 45, untimed on a GPU). Off by default for that compile time and the 7B's null result:
`latency.py --prefill-kernels xla,mosaic`. Such a model also runs a batched decode step's gate/up + SwiGLU (8 to
64 rows) through it with one 64-row tile (STEP_TILES; decode_kernels.MOSAIC_STEP_MLP): the weights are streamed
once and no activation pass follows (H200, session 51: +0.4 to +2.1% at 2B 64 x 20, +0.1 to +1.3% at 7B 64 x 20).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import mosaic_gpu as plgpu

EPILOGUES = ("none", "quick_gelu", "swiglu", "rotary")


def interpret_params() -> Any:
  """Mosaic GPU's interpret mode (the kernels on a CPU, GPU memory spaces and barriers simulated), for tests."""
  from jax._src.pallas.mosaic_gpu.interpret.params import InterpretGPUParams  # not yet public in jax 0.10
  return InterpretGPUParams()


@dataclasses.dataclass(frozen=True)
class GemmTiles:
  """How `fused_matmul` tiles its GEMM (defaults: the best of jax's Hopper GEMM sweep on an H200, session 43)."""
  tile_m: int = 128          # rows of an output tile (a multiple of 64: wgmma's M)
  tile_n: int = 128          # columns of x @ w per compute warpgroup; an output tile holds two of them
  tile_k: int = 64           # depth of one pipeline step
  stages: int = 4            # pipeline steps in flight (SMEM: stages x (tile_m + 2 tile_n) x tile_k x 2 bytes)
  epi_m: int = 64            # output rows per SMEM -> GMEM store
  grid_minor: str = "m"      # the tile walk's fast index ("m" or "n"), in bands of grid_tile_width tiles
  grid_tile_width: int = 8
  chain_tiles: bool = True   # one program's output tiles as one pipeline (no refill bubble), where the K steps
                             # divide by `stages`, the bias (if any) is not staged in SMEM, and every program has
                             # two tiles or more
  bias_via_smem: bool = True  # the bias by TMA into SMEM (timed) or read straight from GMEM in the epilogue (no
                              # barrier, so it chains; untimed, not yet compiled for a GPU: session 44)
  k_splits: int = 1          # K cut into this many ranges, each its own output tile (split-K: more programs for a
                             # weight-bound GEMM of few rows and output tiles); the kernel then writes f32 partial
                             # products (k_splits, M, N) for the caller to sum (plain GEMM only). The decode step's
                             # down projection at 64 rows, summed by XLA: 2B 9.3 us (20 splits) vs XLA's 9.8, 7B 38.1
                             # (4) vs 40.5 (H200, session 53): too little for the model to take it


# Rows from which `applies` hands a GEMM to `fused_linear` (the model's VisionMlp with prefill_kernels="mosaic").
# At 64 frames (50176 rows) fc1's bound is 0.77 of XLA's GEMM + pass, at one frame (784) 1.05 (H200, session 43);
# the crossing is untimed: 8192 rows (~10 frames of 784 patches) is a guess. At batch 16 the ViT's 12544 rows take
# the kernel and the decoder's 5232 do not: +1.3% end to end (H100, session 44).
MIN_ROWS = 8192
MODEL_TILES = GemmTiles()
# The batched decode step's GEMM (at most tile_m rows, weight-bound) with decode_kernels.MOSAIC_STEP_MLP on: one row
# tile (wgmma's 64 rows), the weight streamed once.
STEP_TILES = GemmTiles(tile_m=64, tile_n=128, tile_k=64, stages=4)
# Batch 1's prefill with SMALL_PREFILL on (switch smallprefill): an MLP with an epilogue of SMALL_PREFILL_EPILOGUES
# at fewer rows than MIN_ROWS but at least SMALL_MIN_ROWS through the kernel with 64-row tiles (fc1 at one frame's
# 784 rows: 13 x 20 tiles instead of 7 x 20 for 132 SMs). H200, session 53, alone: fc1 + quick_gelu 18.4 us vs
# XLA's 23.4, the decoder's gate/up + SwiGLU 39.3 vs 36.7 (327 rows padded to 328 and sliced back); with both
# through it the 2B lost end to end (1 x 6 65.2 -> 60.8 frames/s, 1 x 20 28.4 -> 26.7). Now fc1 alone (at most
# ~0.16 ms a call); off, untimed end to end (gpu_all.sh part 40).
SMALL_PREFILL = False
SMALL_PREFILL_EPILOGUES = ("quick_gelu",)
SMALL_MIN_ROWS = 256
SMALL_PREFILL_TILES = GemmTiles(tile_m=64, tile_n=128, tile_k=64, stages=4)
# Whether a model with prefill_kernels="mosaic" runs the ViT's q and k projections from MIN_ROWS rows as GEMMs with
# the rotary in their epilogue (`rotary_linear`; v as XLA's GEMM of its own), so that neither the fp32 rotary pass
# nor the copies of q/k/v out of one qkv product run (at 64 frames ~100 us each a layer in the batch-64 call's
# profile: each reads and writes a (50176, 1280) bf16 array). Read at trace time (decode-kernel switch "rotaryqkv").
# Off: H100, session 55, at 64 frames one projection took 285 us against XLA's GEMM + bias 216 (the cos/sin tables
# are read from GMEM in the epilogue for every column tile, 16 times over), the attention sublayer 2.129 ms against
# the model's 2.128 (16 frames 0.679 / 0.653, one frame 0.146 / 0.089), 2B 64 x 20 230.3 frames/s against 231.5-231.9.
ROTARY_QKV = False
# One warpgroup computes one head (tile_n = head_dim, set per call), with (N, K) weights so that a head of 80
# columns keeps the 128-byte swizzle (with (K, N) weights it takes 32 bytes: 2.9x slower). H100, session 55, the
# ViT's (50176, 1280) x (1280, 3840) GEMM without the rotary: 678 us at tile_m 256 and 3 stages, 697 at 128 and 4,
# cuBLAS 650; with it (1280 columns) 285 / 297 us.
ROTARY_TILES = GemmTiles(tile_m=256, tile_n=80, tile_k=64, stages=3)
# Mosaic GPU interpret-mode parameters for the model's calls off a GPU (tests set them); None: only on a GPU.
INTERPRET: Any = None


def tiles_for(rows: int, epilogue: str) -> GemmTiles | None:
  """The tiles `fused_linear` runs an (rows, K) GEMM with: MODEL_TILES from MIN_ROWS rows; SMALL_PREFILL_TILES
  from SMALL_MIN_ROWS rows for SMALL_PREFILL_EPILOGUES while SMALL_PREFILL is on; STEP_TILES for the decoder's
  gate/up + SwiGLU at a batched decode step's 8 to 64 rows while decode_kernels.MOSAIC_STEP_MLP is on (batch 1's
  step has 2 rows: XLA's GEMVs); else None (XLA's form)."""
  from endovla_jax.model import decode_kernels
  if rows >= MIN_ROWS:
    return MODEL_TILES
  if SMALL_PREFILL and rows >= SMALL_MIN_ROWS and epilogue in SMALL_PREFILL_EPILOGUES:
    return SMALL_PREFILL_TILES
  step = epilogue == "swiglu" and decode_kernels.MOSAIC_STEP_MLP and 8 <= rows <= STEP_TILES.tile_m
  return STEP_TILES if step else None


def applies(rows: int, k: int, n: int, dtype, *, epilogue: str) -> bool:
  """Whether `fused_linear` takes an (rows, k) x (k, n) GEMM (n: gate columns for swiglu) here: enough rows
  (`tiles_for`), widths that fit those tiles, and `_runs_here(dtype)`."""
  t = tiles_for(rows, epilogue)
  return (t is not None and k % t.tile_k == 0 and n % (t.tile_n if epilogue == "swiglu" else 2 * t.tile_n) == 0
          and _runs_here(dtype))


def rotary_applies(rows: int, k: int, n: int, head_dim: int, dtype) -> bool:
  """Whether `rotary_linear` takes an (rows, k) x (k, n) projection of heads of `head_dim` here: ROTARY_QKV on,
  MIN_ROWS rows or more, widths that fit ROTARY_TILES, and `_runs_here(dtype)`."""
  return (ROTARY_QKV and rows >= MIN_ROWS and k % ROTARY_TILES.tile_k == 0 and head_dim % 16 == 0
          and n % (2 * head_dim) == 0 and _runs_here(dtype))


def _runs_here(dtype) -> bool:
  """A 16-bit dtype, no sharding plan active (a kernel call is one device's), and a Hopper GPU (or interpret mode)."""
  from endovla_jax.sharding import active_plan
  return (jnp.dtype(dtype) in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16)) and active_plan() is None
          and (INTERPRET is not None or on_hopper()))


def rotary_qkv(x_nd: jax.Array, w_qkv: jax.Array, b_qkv: jax.Array, cos_nk: jax.Array, sin_nk: jax.Array, *,
               heads: int) -> tuple[jax.Array, jax.Array, jax.Array]:
  """A ViT attention's q and k (each rotated, through `rotary_linear`) and v (XLA's GEMM of its own) from x
  (..., N, D) and its (D, 3 D) qkv projection, with rotary tables broadcastable to (..., N, head_dim): each
  (..., N, heads, head_dim), a dense operand for the attention."""
  *lead, n, d = x_nd.shape
  rows, head_dim = x_nd.size // d, d // heads
  x = x_nd.reshape(rows, d)
  # The tables' first halves (their second repeats them), one row per patch of every frame
  cos, sin = (jnp.broadcast_to(t, (*lead, n, head_dim)).reshape(rows, head_dim)[:, :head_dim // 2]
              for t in (cos_nk, sin_nk))
  q, k = (rotary_linear(x, w_qkv[:, i * d:(i + 1) * d], b_qkv[i * d:(i + 1) * d], cos, sin, head_dim=head_dim)
          for i in (0, 1))
  v = x @ w_qkv[:, 2 * d:] + b_qkv[2 * d:]
  return tuple(t.reshape(*lead, n, heads, head_dim) for t in (q, k, v))


def rotary_linear(x_mk: jax.Array, w_kn: jax.Array, bias_n: jax.Array, cos_mh: jax.Array, sin_mh: jax.Array, *,
                  head_dim: int) -> jax.Array:
  """`rope.apply_rotary` of x @ w + b (rounded to x's dtype first, as the model's XLA form) per head of `head_dim`
  columns, with cos and sin (M, head_dim / 2) float32 (a rotary table's first half), as one `fused_matmul` with
  ROTARY_TILES; any row count (padded as `fused_linear` pads). Differentiable: the backward pass is that of
  `rotary_reference`."""
  return _rotary_linear(x_mk, w_kn, bias_n, cos_mh, sin_mh, head_dim)


def rotary_reference(x_mk, w_kn, bias_n, cos_mh, sin_mh, head_dim: int) -> jax.Array:
  """What `rotary_linear` computes, in XLA's ops."""
  from endovla_jax.model.rope import apply_rotary
  m, n = x_mk.shape[0], w_kn.shape[1]
  y = (jnp.dot(x_mk, w_kn, preferred_element_type=jnp.float32) + bias_n.astype(jnp.float32)).astype(x_mk.dtype)
  cos, sin = (jnp.concatenate([t, t], axis=-1) for t in (cos_mh, sin_mh))
  out = apply_rotary(y.reshape(m, n // head_dim, head_dim).astype(jnp.float32), cos, sin)
  return out.reshape(m, n).astype(x_mk.dtype)


@functools.partial(jax.custom_vjp, nondiff_argnums=(5,))
def _rotary_linear(x_mk, w_kn, bias_n, cos_mh, sin_mh, head_dim):
  m = x_mk.shape[0]
  tiles = dataclasses.replace(ROTARY_TILES, tile_n=head_dim)
  pad = row_padding(m, tiles.tile_m)
  padded = (lambda a: jnp.pad(a, ((0, pad), (0, 0)))) if pad else (lambda a: a)  # noqa: E731
  matmul = fused_matmul if INTERPRET is not None else _fused_matmul_jit  # unwrapped in interpret mode: see above
  out = matmul(padded(x_mk), w_kn.T, bias_n, epilogue="rotary", tiles=tiles, weights_nk=True,
               rotary=(padded(cos_mh), padded(sin_mh)), interpret=INTERPRET)
  return out[:m] if pad else out


def _rotary_linear_fwd(x_mk, w_kn, bias_n, cos_mh, sin_mh, head_dim):
  return _rotary_linear(x_mk, w_kn, bias_n, cos_mh, sin_mh, head_dim), (x_mk, w_kn, bias_n, cos_mh, sin_mh)


def _rotary_linear_bwd(head_dim, operands, cotangent):
  _, vjp = jax.vjp(lambda *args: rotary_reference(*args, head_dim), *operands)
  return vjp(cotangent)


_rotary_linear.defvjp(_rotary_linear_fwd, _rotary_linear_bwd)


def on_hopper() -> bool:
  """Whether the default device is a Hopper GPU (compute capability 9.0: wgmma, which Ampere and Blackwell lack)."""
  dev = jax.devices()[0]
  return dev.platform == "gpu" and str(getattr(dev, "compute_capability", "")) == "9.0"


def fused_activation(x: jax.Array, linear: Any, *, epilogue: str, up: Any = None) -> jax.Array | None:
  """quick_gelu(linear(x)), or silu(linear(x)) * up(x) for epilogue="swiglu", through `fused_linear` for a model
  `layers.Linear` (and its sibling `up`) where `applies` and no LoRA adapter is on; None where XLA's form runs."""
  layers = (linear,) if up is None else (linear, up)
  rows = x.size // x.shape[-1]
  if (any(layer.lora is not None and layer.lora.enabled for layer in layers)
      or not applies(rows, linear.in_features, linear.out_features, linear.dtype, epilogue=epilogue)):
    return None
  weight = lambda layer: layer.kernel[...].astype(layer.dtype)  # noqa: E731
  bias = None if linear.bias is None else linear.bias[...].astype(linear.dtype)
  h = fused_linear(x.reshape(rows, -1).astype(linear.dtype), weight(linear), bias,
                   up_kn=None if up is None else weight(up), epilogue=epilogue)
  return h.reshape(x.shape[:-1] + (linear.out_features,))


def fused_linear(x_mk: jax.Array, w_kn: jax.Array, bias_n: jax.Array | None = None, *,
                 up_kn: jax.Array | None = None, epilogue: str) -> jax.Array:
  """`fused_matmul` with `tiles_for(rows, epilogue)` (MODEL_TILES where that is None) for any row count (rows
  zero-padded, and the padding sliced off, only when they are not a multiple of 8 or fewer than tile_m).
  Differentiable: the backward pass is that of `reference` (XLA's ops), so a training step may run through it."""
  return _fused_linear(x_mk, w_kn, bias_n, up_kn, epilogue)


def reference(x_mk: jax.Array, w_kn: jax.Array, bias_n: jax.Array | None = None, up_kn: jax.Array | None = None,
              epilogue: str = "none") -> jax.Array:
  """What `fused_matmul` computes, in XLA's ops: f32 products, bias and activation, rounded once at the end."""
  y = jnp.dot(x_mk, w_kn, preferred_element_type=jnp.float32)
  if bias_n is not None:
    y = y + bias_n.astype(jnp.float32)
  if epilogue == "quick_gelu":
    y = _quick_gelu(y)
  elif epilogue == "swiglu":
    y = _silu(y) * jnp.dot(x_mk, up_kn, preferred_element_type=jnp.float32)
  return y.astype(x_mk.dtype)


def row_padding(m: int, tile_m: int) -> int:
  """Zero rows to append to an (m, K) input for `fused_matmul` (M a multiple of 8 and at least tile_m)."""
  return max(tile_m, m + -m % 8) - m


@functools.partial(jax.custom_vjp, nondiff_argnums=(4,))
def _fused_linear(x_mk, w_kn, bias_n, up_kn, epilogue):
  m = x_mk.shape[0]
  tiles = tiles_for(m, epilogue) or MODEL_TILES
  pad = row_padding(m, tiles.tile_m)
  # Interpret mode (tests) calls it unwrapped: its kernel's io_callbacks, run from inside another executable, can
  # deadlock the CPU client (2 hangs in 10 runs of tests/test_prefill_kernels.py on 2 cores; 0 in 8 unwrapped).
  matmul = fused_matmul if INTERPRET is not None else _fused_matmul_jit
  out = matmul(jnp.pad(x_mk, ((0, pad), (0, 0))) if pad else x_mk, w_kn, bias_n, up_kn=up_kn,
               epilogue=epilogue, tiles=tiles, interpret=INTERPRET)
  return out[:m] if pad else out


def _fused_linear_fwd(x_mk, w_kn, bias_n, up_kn, epilogue):
  return _fused_linear(x_mk, w_kn, bias_n, up_kn, epilogue), (x_mk, w_kn, bias_n, up_kn)


def _fused_linear_bwd(epilogue, operands, cotangent):
  _, vjp = jax.vjp(lambda *args: reference(*args, epilogue=epilogue), *operands)
  return vjp(cotangent)


_fused_linear.defvjp(_fused_linear_fwd, _fused_linear_bwd)


def _quick_gelu(y: jax.Array) -> jax.Array:  # vision.quick_gelu, x * sigmoid(1.702 x)
  return y / (1.0 + jnp.exp(-1.702 * y))


def _silu(y: jax.Array) -> jax.Array:
  return y / (1.0 + jnp.exp(-y))


def swizzled(columns: int, dtype) -> tuple:
  """SMEM transforms for a tile with `columns` minor columns: 8-row tiling and the widest swizzle that fits a row."""
  swizzle = plgpu.find_swizzle(columns * jnp.dtype(dtype).itemsize * 8)
  return plgpu.TilingTransform((8, swizzle // jnp.dtype(dtype).itemsize)), plgpu.SwizzleTransform(swizzle)


def swiglu_tanh(gate: jax.Array, up: jax.Array) -> jax.Array:
  """silu(gate) * up as a kernel epilogue computes it: (g u / 2) (1 + tanh(g / 2)), one tanh.approx per element."""
  half = 0.5 * gate * up
  return half + half * jnp.tanh(0.5 * gate)


def fused_matmul(x_mk: jax.Array, w_kn: jax.Array, bias_n: jax.Array | None = None, *,
                 up_kn: jax.Array | None = None, epilogue: str = "none", tiles: GemmTiles = GemmTiles(),
                 weights_nk: bool = False, rotary: tuple[jax.Array, jax.Array] | None = None,
                 num_programs: int | None = None, interpret: Any = None) -> jax.Array:
  """(M, N): x @ w + bias ("none"), quick_gelu(x @ w + bias) ("quick_gelu"), or silu(x @ w) * (x @ up) with w the
  gate and `up_kn` the up projection ("swiglu", no bias). M must be a multiple of 8 and at least tile_m (the last
  row tile overlaps the one before it), N and K multiples of 2 tile_n (tile_n for swiglu) and tile_k: pad rows
  outside otherwise (`fused_linear` does). With tiles.k_splits = S > 1: (S, M, N) float32, the products of x and
  w over each of S equal K ranges (their sum is x @ w; "none" without a bias only). `weights_nk`: w (and up) given
  as (N, K). "rotary": `rope.apply_rotary` of the rounded x @ w + b per head of tile_n columns, with
  rotary=(cos, sin), each (M, tile_n / 2) float32."""
  if epilogue not in EPILOGUES:
    raise ValueError(f"fused_matmul: epilogue={epilogue!r}, expected one of {EPILOGUES}")
  swiglu = epilogue == "swiglu"
  if swiglu != (up_kn is not None) or (swiglu and bias_n is not None):
    raise ValueError("fused_matmul: epilogue='swiglu' takes the gate as w and the up projection as up_kn, no bias; "
                     "the other epilogues take no up_kn")
  if (epilogue == "rotary") != (rotary is not None):
    raise ValueError("fused_matmul: epilogue='rotary' takes rotary=(cos, sin), the other epilogues no rotary")
  if weights_nk and interpret is not None:  # Mosaic's interpreter (jax 0.10) takes no transposed wgmma operand and
    # has no swizzles: the same products from the (K, N) weights
    w_kn, up_kn, weights_nk = w_kn.T, None if up_kn is None else up_kn.T, False
  (m, k), (k2, n) = x_mk.shape, w_kn.shape[::-1] if weights_nk else w_kn.shape
  if k != k2 or x_mk.dtype != w_kn.dtype or (swiglu and (up_kn.shape != w_kn.shape or up_kn.dtype != w_kn.dtype)):
    up = "" if up_kn is None else f", up {up_kn.shape} {up_kn.dtype}"
    raise ValueError(f"fused_matmul: x {x_mk.shape} {x_mk.dtype}, w {w_kn.shape} {w_kn.dtype}{up} do not multiply")
  tm, tk, epi_m, splits = tiles.tile_m, tiles.tile_k, tiles.epi_m, tiles.k_splits
  if splits < 1:
    raise ValueError(f"fused_matmul: k_splits={splits}, expected 1 or more K ranges")
  if splits > 1 and (epilogue != "none" or bias_n is not None or k % (splits * tk)):
    raise ValueError(f"fused_matmul: k_splits={splits} takes a plain GEMM (no bias, epilogue 'none') with K={k} a "
                     f"multiple of k_splits x tile_k={splits * tk}")
  # Each compute warpgroup owns wg_n output columns of a tile: tile_n columns of x @ w, or for swiglu tile_n / 2
  # columns of each of gate and up (two accumulators, so its registers hold as much as one tile_n accumulator).
  wg_n = tiles.tile_n // 2 if swiglu else tiles.tile_n
  cta_n = 2 * wg_n
  if m % 8 or m < tm or n % cta_n or k % tk or tm % epi_m or tm % 64:
    raise ValueError(f"fused_matmul: M={m} must be a multiple of 8 and at least tile_m={tm}; N={n}, K={k} "
                     f"multiples of {cta_n} and tile_k={tk} (and tile_m of 64 and of epi_m={epi_m})")
  if bias_n is not None and bias_n.shape != (n,):
    raise ValueError(f"fused_matmul: bias {bias_n.shape}, expected ({n},)")
  if tiles.grid_minor not in ("m", "n"):
    raise ValueError(f"fused_matmul: grid_minor={tiles.grid_minor!r}, expected 'm' or 'n'")
  pair = wg_n // 2  # rotary: a warpgroup's columns are one head, its two halves rotated pairwise
  if rotary is not None and (wg_n % 16 or any(t.shape != (m, pair) or t.dtype != jnp.float32 for t in rotary)):
    shapes = [(t.shape, str(t.dtype)) for t in rotary]
    raise ValueError(f"fused_matmul: epilogue='rotary' takes tile_n={wg_n} (the head width, a multiple of 16) and "
                     f"cos, sin of ({m}, {pair}) float32; got {shapes}")
  m_iters, n_iters, k_iters = pl.cdiv(m, tm), n // cta_n, k // (tk * splits)  # k_iters: steps of one K range
  tiles_per_split = m_iters * n_iters
  dtype = x_mk.dtype
  out_dtype = jnp.float32 if splits > 1 else dtype
  if num_programs is None:
    dev = jax.devices()[0]
    num_programs = dev.core_count if dev.platform == "gpu" else 2
  # Chained tiles: the memory warpgroup loads a program's next tile while its compute warpgroups finish the current
  # one (and run its epilogue), instead of refilling the pipeline from empty at every tile. jax's pipeline chains
  # only when the K steps divide by the steps in flight, and a program needs a first and a last tile. Not with the
  # bias staged in SMEM: with that scope's extra barrier a chained pipeline deadlocks in interpret mode (the TMA
  # itself is not the cause: a bias read from GMEM with the barrier still allocated hangs too).
  smem_bias = bias_n is not None and tiles.bias_via_smem
  # Only where there are more tiles than programs: otherwise chaining (two tiles a program or more) halves the
  # programs that stream the weights (a 64-row step's 2B gate/up, 70 tiles: 22.4 us chained, 15.3 not; the 7B's
  # 148 tiles on 132 SMs: 64.6 chained, 76.9 not; H200, session 51).
  chained = (tiles.chain_tiles and k_iters % tiles.stages == 0 and splits * tiles_per_split > num_programs
             and not smem_bias)
  num_programs = min(num_programs, splits * tiles_per_split // (2 if chained else 1))
  n_weights = 2 if swiglu else 1
  # Each warpgroup's bias slot starts 128 bytes apart (a TMA's SMEM address; 80 columns of bf16 are 160 bytes)
  bias_slot = wg_n if bias_n is None else wg_n + -wg_n % (128 // jnp.dtype(bias_n.dtype).itemsize)

  def pipeline(step, compute_context, state=None):
    # One swizzle for both operands (Mosaic's layout inference finds no layouts for a wgmma of mixed swizzles): the
    # widest whose tile divides tile_k and, for (K, N) weights, a warpgroup's columns (128 bytes at the model's
    # tiles, 32 at a head of 80 columns); (N, K) weights keep tile_k's at any warpgroup width of 8 rows.
    transforms = swizzled(tk if weights_nk else math.gcd(tk, wg_n), dtype)
    weight_spec = (plgpu.BlockSpec((cta_n, tk), lambda kk: (0, kk), transforms=transforms, memory_space=plgpu.SMEM)
                   if weights_nk else
                   plgpu.BlockSpec((tk, cta_n), lambda kk: (kk, 0), transforms=transforms, memory_space=plgpu.SMEM))
    return plgpu.emit_pipeline_warp_specialized(
        step, grid=(k_iters,), memory_registers=40, wg_axis="wg", num_compute_wgs=2,
        max_concurrent_steps=tiles.stages, compute_context=compute_context, pipeline_state=state,
        in_specs=[plgpu.BlockSpec((tm, tk), lambda kk: (0, kk), transforms=transforms,
                                  memory_space=plgpu.SMEM)] + [weight_spec] * n_weights)

  def body(x_gmem, *refs):
    w_gmems, refs = refs[:n_weights], refs[n_weights:]
    bias_gmem, refs = (refs[0], refs[1:]) if bias_n is not None else (None, refs)
    (cos_gmem, sin_gmem, out_gmem) = refs if rotary is not None else (None, None) + refs
    unused = lambda *_, **__: None  # noqa: E731 - the allocations do not depend on the bodies

    @functools.partial(pl.run_scoped, allocations=pipeline(unused, unused).get_allocations(x_gmem, *w_gmems),
                       out_smem=(plgpu.SMEM((2, epi_m, wg_n), out_dtype, transforms=swizzled(wg_n, out_dtype))
                                 if rotary is None else plgpu.SMEM((2, 2, epi_m, pair), out_dtype)),
                       bias_smem=plgpu.SMEM((2, bias_slot), bias_gmem.dtype) if smem_bias else None,
                       bias_arrived=plgpu.Barrier(num_barriers=2) if smem_bias else None,
                       collective_axes="wg")
    def scope(allocations, out_smem, bias_smem, bias_arrived):
      wg = lax.axis_index("wg")

      @plgpu.nd_loop((splits * tiles_per_split,), collective_axes="sm")
      def output_tile(info):
        (linear,) = info.index
        split, linear = linear // tiles_per_split, linear % tiles_per_split
        # Bands of grid_tile_width tiles along the minor dimension, walked in a snake, so that programs running
        # at once share x rows or w columns in L2.
        mi, ni = plgpu.planar_snake(linear, (m_iters, n_iters), 0 if tiles.grid_minor == "m" else 1,
                                    tiles.grid_tile_width)
        k_range = pl.ds(pl.multiple_of(split * k_iters * tk, tk), k_iters * tk)
        cols = pl.ds(ni * cta_n + wg * wg_n, wg_n)  # this warpgroup's columns of the output (and of w, bias)
        row0 = pl.multiple_of(lax.min(mi * tm, m - tm), 8)  # the last tile ends at row m (see the module doc)

        def compute_context(run):
          @functools.partial(pl.run_scoped, accs=[plgpu.ACC((tm, wg_n), jnp.float32) for _ in range(n_weights)])
          def accumulate(accs):
            if smem_bias:  # fetched while the main loop runs
              plgpu.copy_gmem_to_smem(bias_gmem.at[cols], bias_smem.at[wg, :wg_n], bias_arrived.at[wg])
            run(accs)
            y = accs[0][...]
            if bias_gmem is not None:
              if smem_bias:
                plgpu.barrier_wait(bias_arrived.at[wg])
              bias = bias_smem[wg, :wg_n] if smem_bias else bias_gmem[cols]
              y = y + lax.broadcast_in_dim(bias.astype(jnp.float32), (tm, wg_n), [1])
            if epilogue == "quick_gelu":  # y sigmoid(1.702 y) = y/2 + y/2 tanh(0.851 y)
              half = 0.5 * y
              y = half + half * jnp.tanh(0.851 * y)
            elif swiglu:
              y = swiglu_tanh(y, accs[1][...])
            elif rotary is not None:  # rope.apply_rotary of the rounded product: (lo, hi) -> (lo c - hi s, hi c + lo s)
              y = y.astype(out_dtype).astype(jnp.float32)
              lo, hi = y[:, :pair], y[:, pair:]
              rows = pl.ds(row0, tm)
              # Straight from GMEM into the product's layout (Mosaic's unoptimized transfer; its interpreter
              # takes a plain read)
              c, s = (t[rows, :] if interpret is not None else plgpu.load(t, (rows, slice(None)), optimized=False)
                      for t in (cos_gmem, sin_gmem))
              parts = ((lo * c - hi * s).astype(out_dtype), (hi * c + lo * s).astype(out_dtype))
              for e in range(tm // epi_m):
                plgpu.wait_smem_to_gmem(0, wait_read_only=True)
                for i, part in enumerate(parts):
                  out_smem[wg, i] = part[e * epi_m:(e + 1) * epi_m]
                plgpu.commit_smem()
                for i in range(2):
                  plgpu.copy_smem_to_gmem(out_smem.at[wg, i], out_gmem.at[pl.ds(row0 + e * epi_m, epi_m),
                                                                           pl.ds(cols.start + i * pair, pair)])
              return
            y = y.astype(out_dtype)
            out = out_gmem.at[split] if splits > 1 else out_gmem
            for e in range(tm // epi_m):
              plgpu.wait_smem_to_gmem(0, wait_read_only=True)  # this warpgroup's store slot is free again
              out_smem[wg] = y[e * epi_m:(e + 1) * epi_m]
              plgpu.commit_smem()
              plgpu.copy_smem_to_gmem(out_smem.at[wg], out.at[pl.ds(row0 + e * epi_m, epi_m), cols])

        def step(_, x_smem, *rest):
          *w_smems, accs = rest
          for w_smem, acc in zip(w_smems, accs):
            if not weights_nk:
              plgpu.wgmma(acc, x_smem, w_smem.at[:, pl.ds(wg * wg_n, wg_n)])
            else:
              plgpu.wgmma(acc, x_smem, plgpu.transpose_ref(w_smem.at[pl.ds(wg * wg_n, wg_n)], (1, 0)))
          plgpu.wgmma_wait(0)
          return accs

        state = None
        if chained:  # START on a program's first tile, STOP on its last (which also drains the barriers)
          phase = plgpu.PipelinePipeline
          state = jnp.where(info.local_index == 0, int(phase.START),
                            jnp.where(info.local_index == info.num_local_steps - 1, int(phase.STOP), int(phase.STEADY)))
        pipeline(step, compute_context, state)(x_gmem.at[pl.ds(row0, tm), k_range],
                                        *(w.at[pl.ds(ni * cta_n, cta_n), k_range] if weights_nk else
                                          w.at[k_range, pl.ds(ni * cta_n, cta_n)] for w in w_gmems),
                                        allocations=allocations)

    plgpu.wait_smem_to_gmem(0, wait_read_only=True)  # every store has left SMEM before the kernel ends

  args = ((x_mk, w_kn) + (() if up_kn is None else (up_kn,)) + (() if bias_n is None else (bias_n,))
          + (() if rotary is None else tuple(rotary)))
  out_shape = (splits, m, n) if splits > 1 else (m, n)
  kernel = plgpu.kernel(body, out_type=jax.ShapeDtypeStruct(out_shape, out_dtype), grid=(num_programs,),
                        grid_names=("sm",), num_threads=3, thread_name="wg",
                        compiler_params=plgpu.CompilerParams(lowering_semantics=plgpu.LoweringSemantics.Warpgroup,
                                                             approx_math=True),
                        interpret=interpret)
  return kernel(*args)


# The model calls one kernel per layer (the 2B: 32 ViT + 28 decoder MLPs) at a few shapes. As one jitted function
# each shape is traced and lowered once (a shared private function in the module) instead of once a layer: on a
# CPU the 2B's batch-64 prefill traced + lowered in 23.3 s with 60 inlined kernels, 2.0 s this way (session 45).
# XLA compiles a Mosaic kernel once per kernel hash either way.
_fused_matmul_jit = jax.jit(fused_matmul, static_argnames=("epilogue", "tiles", "weights_nk", "num_programs",
                                                                  "interpret"))
