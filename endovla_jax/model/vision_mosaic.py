"""The ViT's per-frame self-attention as a Mosaic GPU (Hopper wgmma) flash attention at head_dim 80 (experimental).

Why: at 64 frames cuDNN runs the 2B's ViT attention (64 x 784 patches x 16 heads, head_dim 80) at 262 TFLOP/s
(H200, session 53; ~25 ms of the ~264 ms batch-64 call); its kernel's name ("..._64x128x128_...") suggests
128-wide head tiles, of which 80 columns would be useful. jax's Mosaic GPU attention takes head_dim multiples of 64
only, and the Pallas Triton form (`vision_kernels.frame_attention`) splits 80 into dots of 64 and 16 columns and
ran at 219 TFLOP/s. wgmma itself takes a K of any multiple of 16 and an N of any multiple of 8: here q k^T has K = 80
and p v has N = 80, with SMEM rows of 80 bf16 (160 bytes) under the widest swizzle that fits them (32 bytes).
Nothing is padded; the last query block's overlap computes 896 query rows for 784 (keys: 7 whole blocks).

`frame_attention_wgmma(q, k, v)` = softmax(q k^T / sqrt(D)) v for every (frame, head), no mask, on the stacked
layout (I, P, H, D), as `layers.dot_product_attention(q, k, v, None)`. One program per (block of 2 x 64 queries,
head, frame): two compute warpgroups each own 64 query rows (q in SMEM, an f32 (64, D) accumulator and the online
softmax's row max and sum in registers), a memory warpgroup streams the frame's keys and values in blocks of
`block_kv` rows through `stages` SMEM slots (`plgpu.emit_pipeline_warp_specialized`). P must be a multiple of
block_kv (784 = 7 x 112) and at least 128: the last query block starts 128 rows before the end (it recomputes rows
of the block before it and writes the same values), so nothing is masked and every copy stays in bounds.

A model with attention="cudnn" runs its ViT's stacked attention through it where FRAME_ATTENTION wants it (by
default a Sampler's traces from MIN_FRAMES frames) and it applies (`model_attention`); its backward pass is the
model's XLA attention, so training keeps cuDNN. Timed on an H100 (sessions 54-55, `gpu_all.sh` parts 43-45): alone
at 64 frames 0.639-0.698 ms against cuDNN's 0.729-0.776 (10-13% less; 4 stages, the model's, against 0.713 at 2),
right to bf16 rounding (max abs diff 2e-3); end to end 2B 64 x 20 +0.2 to +1.7%, 7B 64 x 20 +0.0 and +1.2%.
None of the scheduling options (`frame_attention_wgmma`'s keywords) gained alone. Tests:
tests/test_vision_kernels.py (Mosaic GPU's interpret mode on a CPU, where both products are computed from the
loaded values, against numpy; lowered for CUDA with the wgmma products and with every option).
"""

from __future__ import annotations

import contextlib
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import mosaic_gpu as plgpu

from endovla_jax.model.prefill_kernels import swizzled
from endovla_jax.model.vision_kernels import xla_attention_grads

_ROWS = 64  # query rows of one compute warpgroup (wgmma's M)
# Where a model with attention="cudnn" runs its ViT's stacked attention through `model_attention` instead of cuDNN
# (`wanted`): "sampling", in a Sampler's traces of the tower (`sampling_trace`) from MIN_FRAMES frames; True, every
# trace (decode-kernel switch "vitwgmma"); False, none (switch "vitcudnn"). Not for training: the kernel's backward
# is XLA's attention (the (P, P) probabilities of every head in memory), where cuDNN's is a fused flash backward.
# Read at trace time. H100, sessions 54-55 (latency.py, same tokens): 2B 64 x 20 +0.2 to +1.7% frames/s in seven
# A/Bs (session 55 as the default: 236.9 / 238.2 against 235.2 with vitcudnn; 235.0 / 233.7 against 232.5), 2B
# 16 x 20 +0.9% (165.5 / 164.0), 7B 64 x 20 +0.0% (session 54) and +1.2% (98.8 / 97.6); first call +7 to +10 s (the
# kernel traced once a shape). One frame alone is within 0.003 ms of cuDNN, so batch 1 keeps cuDNN.
FRAME_ATTENTION: bool | str = "sampling"
MIN_FRAMES = 16  # the fewest frames timed end to end with a gain (2B 16 x 20, above)
_IN_SAMPLER = False  # set while a Sampler traces its vision tower
BLOCK_KV = 112  # keys a pipeline step: 784 patches = 7 x 112
# Mosaic GPU interpret-mode parameters for the model's calls off a GPU (tests set them); None: only on a Hopper GPU.
INTERPRET: Any = None
# The model's `frame_attention_wgmma` options, read at trace time. 4 stages: 0.639 ms at 64 frames against 0.713 at
# 2 and cuDNN's 0.735 (H100, session 54; 6 exceed SMEM). The others (decode-kernel switches vitapprox, vitpingpong,
# vitinplace, vitrelease) are off: alone at 64 frames none beat the plain kernel's 0.698 ms in the same process
# (0.695-0.743; H100, session 54).
STAGES = 4
APPROX_MATH = False
PING_PONG = False
IN_PLACE = False
EARLY_RELEASE = False


@contextlib.contextmanager
def sampling_trace():
  """Marks the traces inside the block as a Sampler's (where FRAME_ATTENTION="sampling" applies)."""
  global _IN_SAMPLER
  saved, _IN_SAMPLER = _IN_SAMPLER, True
  try:
    yield
  finally:
    _IN_SAMPLER = saved


def wanted(frames: int) -> bool:
  """Whether a stacked ViT attention over `frames` frames traced now should take `model_attention` (FRAME_ATTENTION)."""
  return FRAME_ATTENTION is True or (FRAME_ATTENTION == "sampling" and _IN_SAMPLER and frames >= MIN_FRAMES)


def model_options() -> dict:
  """`frame_attention_wgmma`'s keywords as the model passes them now."""
  return dict(stages=STAGES, approx_math=APPROX_MATH, ping_pong=PING_PONG, in_place=IN_PLACE,
              early_release=EARLY_RELEASE)


def model_attention(q_iphd: jax.Array, k_iphd: jax.Array, v_iphd: jax.Array) -> jax.Array | None:
  """`frame_attention_wgmma` where it applies (a Hopper GPU, bf16/fp16, P a multiple of BLOCK_KV and at least 128,
  head_dim a multiple of 16, no sharding plan: a kernel call is one device's), differentiable through the XLA
  form; None elsewhere (the caller's form runs)."""
  from endovla_jax.model.prefill_kernels import on_hopper
  from endovla_jax.sharding import active_plan
  _, patches, _, head_dim = q_iphd.shape
  if (patches % BLOCK_KV or patches < 2 * _ROWS or head_dim % 16 or active_plan() is not None
      or (INTERPRET is None and not on_hopper())
      or jnp.dtype(q_iphd.dtype) not in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16))):
    return None
  return _differentiable(q_iphd, k_iphd, v_iphd)


@jax.custom_vjp
def _differentiable(q_iphd, k_iphd, v_iphd):
  # One jitted kernel shared by the tower's layers: traced and lowered once a shape, not once a layer (as
  # prefill_kernels' GEMM); interpret mode (tests) calls it unwrapped, as prefill_kernels does.
  attention = frame_attention_wgmma if INTERPRET is not None else _frame_attention_jit
  return attention(q_iphd, k_iphd, v_iphd, block_kv=BLOCK_KV, interpret=INTERPRET, **model_options())


def _differentiable_fwd(q_iphd, k_iphd, v_iphd):
  return _differentiable(q_iphd, k_iphd, v_iphd), (q_iphd, k_iphd, v_iphd)


_differentiable.defvjp(_differentiable_fwd, xla_attention_grads)


def frame_attention_wgmma(q_iphd: jax.Array, k_iphd: jax.Array, v_iphd: jax.Array, *, block_kv: int = 112,
                          stages: int = 4, approx_math: bool = False, ping_pong: bool = False,
                          in_place: bool = False, early_release: bool = False, interpret: Any = None) -> jax.Array:
  """softmax(q k^T / sqrt(D)) v over each frame's P patches, per head: (I, P, H, D) bf16/fp16 each -> (I, P, H, D).
  P a multiple of block_kv (a multiple of 16) and at least 128; D a multiple of 16.

  Scheduling options (the GPU path's; the interpreter computes the same values without them): `approx_math`,
  exp2 as the hardware's approximation; `ping_pong`, the two compute warpgroups take turns on the tensor cores
  (one's softmax runs while the other's products do); `in_place`, p v accumulates into the rescaled accumulator
  (no zeroed block and add); `early_release`, a key slot goes back to the memory warpgroup once q k^T has read it
  rather than at the step's end."""
  frames, patches, heads, head_dim = q_iphd.shape
  if k_iphd.shape != q_iphd.shape or v_iphd.shape != q_iphd.shape or len({q_iphd.dtype, k_iphd.dtype,
                                                                           v_iphd.dtype}) != 1:
    raise ValueError(f"frame_attention_wgmma: q {q_iphd.shape} {q_iphd.dtype}, k {k_iphd.shape} {k_iphd.dtype}, "
                     f"v {v_iphd.shape} {v_iphd.dtype}: expected one shape and dtype")
  if jnp.dtype(q_iphd.dtype) not in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16)):
    raise ValueError(f"frame_attention_wgmma: dtype {q_iphd.dtype}, expected bfloat16 or float16")
  if head_dim % 16 or block_kv % 16 or patches % block_kv or patches < 2 * _ROWS:
    raise ValueError(f"frame_attention_wgmma: P={patches} must be a multiple of block_kv={block_kv} and at least "
                     f"{2 * _ROWS}; head_dim={head_dim} and block_kv multiples of 16")
  dtype = q_iphd.dtype
  kv_steps = patches // block_kv
  q_blocks = pl.cdiv(patches, 2 * _ROWS)
  scale_log2 = head_dim ** -0.5 * math.log2(math.e)  # exp(x) = exp2(x log2 e): the scale and log2 e in one multiply

  gpu = interpret is None  # the scheduling options are the GPU path's (see above)
  ping_pong, in_place, early_release = (gpu and option for option in (ping_pong, in_place, early_release))

  def body(q_gmem, k_gmem, v_gmem, out_gmem):
    frame, head, qb = lax.axis_index("frame"), lax.axis_index("head"), lax.axis_index("q")
    # The last block moves back to end at row P (see the module doc).
    base = pl.multiple_of(lax.min(qb * 2 * _ROWS, patches - 2 * _ROWS), 8)
    kv_spec = plgpu.BlockSpec((block_kv, head_dim), lambda j: (j, 0), transforms=swizzled(head_dim, dtype),
                              memory_space=plgpu.SMEM)

    @functools.partial(pl.run_scoped, q_smem=plgpu.SMEM((2, _ROWS, head_dim), dtype,
                                                        transforms=swizzled(head_dim, dtype)),
                       q_arrived=plgpu.Barrier(num_barriers=2), turn=plgpu.Barrier(num_arrivals=2),
                       collective_axes="wg")
    def scope(q_smem, q_arrived, turn):
      wg = lax.axis_index("wg")
      rows = pl.ds(base + wg * _ROWS, _ROWS)
      my_q = q_smem.at[wg]

      def take_turns():  # both compute warpgroups arrive, then go on: they alternate phases from here
        if ping_pong:
          plgpu.barrier_arrive(turn)
          plgpu.barrier_wait(turn)

      def compute_context(run):
        plgpu.copy_gmem_to_smem(q_gmem.at[frame, rows, head], my_q, q_arrived.at[wg])
        plgpu.barrier_wait(q_arrived.at[wg])
        # The carry in wgmma's accumulator layout (and its rows' reduction) from the start; Mosaic's interpreter
        # has no layouts.
        cast = (lambda x, _: x) if not gpu else plgpu.layout_cast  # noqa: E731
        row_layout = plgpu.Layout.WGMMA.reduce(1)
        carry = (cast(jnp.zeros((_ROWS, head_dim), jnp.float32), plgpu.Layout.WGMMA),
                 cast(jnp.full((_ROWS,), -jnp.inf, jnp.float32), row_layout),
                 cast(jnp.zeros((_ROWS,), jnp.float32), row_layout))
        # Warpgroup 1 starts one phase behind warpgroup 0, and warpgroup 0 makes up the phase at the end.
        pl.when(wg == 1)(take_turns)
        acc, _, row_sum = run(carry)
        pl.when(wg == 0)(take_turns)
        out = (acc / lax.broadcast_in_dim(row_sum, acc.shape, [0])).astype(dtype)
        my_q[...] = out  # q is no longer read: its slot stages the output
        plgpu.commit_smem()
        plgpu.copy_smem_to_gmem(my_q, out_gmem.at[frame, rows, head])
        plgpu.wait_smem_to_gmem(0)

      def step(_, k_smem, v_smem, *barriers_and_carry):
        *consumed, (acc, row_max, row_sum) = barriers_and_carry

        def scores(acc_ref):
          plgpu.wgmma(acc_ref, my_q, plgpu.transpose_ref(k_smem, (1, 0)))
          take_turns()  # the other warpgroup's p v can issue while this product runs
          plgpu.wgmma_wait(0)
          return acc_ref[...]
        if gpu:
          s = pl.run_scoped(scores, plgpu.ACC((_ROWS, block_kv), jnp.float32))
        else:  # Mosaic's interpreter (jax 0.10) takes neither a transposed wgmma operand nor one in registers: the
          # same products from the values
          s = lax.dot_general(my_q[...], k_smem[...], (((1,), (1,)), ((), ())), preferred_element_type=jnp.float32)
        if early_release:
          plgpu.barrier_arrive(consumed[0])
        s = s * scale_log2
        new_max = jnp.maximum(row_max, s.max(axis=1))
        correction = jnp.exp2(row_max - new_max)
        p = jnp.exp2(s - lax.broadcast_in_dim(new_max, s.shape, [0]))
        row_sum = row_sum * correction
        take_turns()
        row_sum = row_sum + p.sum(axis=1)
        rescaled = acc * lax.broadcast_in_dim(correction, acc.shape, [0])
        if in_place:
          def accumulate(acc_ref):
            plgpu.wgmma(acc_ref, p.astype(dtype), v_smem)
          acc = pl.run_state(accumulate)(plgpu.ACC.init(rescaled))
        else:
          def attend(acc_ref):  # p v into a zeroed accumulator, then added (in place timed no faster)
            plgpu.wgmma(acc_ref, p.astype(dtype), v_smem)
            plgpu.wgmma_wait(0)
            return acc_ref[...]
          acc = rescaled + (pl.run_scoped(attend, plgpu.ACC((_ROWS, head_dim), jnp.float32)) if gpu else
                            jnp.dot(p.astype(dtype), v_smem[...], preferred_element_type=jnp.float32))
        if early_release:
          plgpu.barrier_arrive(consumed[1])
        return acc, new_max, row_sum

      plgpu.emit_pipeline_warp_specialized(
          step, grid=(kv_steps,), memory_registers=40, wg_axis="wg", num_compute_wgs=2,
          max_concurrent_steps=min(stages, kv_steps), compute_context=compute_context,
          manual_consumed_barriers=early_release,
          in_specs=[kv_spec, kv_spec])(k_gmem.at[frame, :, head], v_gmem.at[frame, :, head])

  kernel = plgpu.kernel(body, out_type=jax.ShapeDtypeStruct(q_iphd.shape, dtype),
                        grid=(frames, heads, q_blocks), grid_names=("frame", "head", "q"), num_threads=3,
                        thread_name="wg",
                        compiler_params=plgpu.CompilerParams(approx_math=approx_math,
                                                             lowering_semantics=plgpu.LoweringSemantics.Warpgroup),
                        interpret=interpret)
  return kernel(q_iphd, k_iphd, v_iphd)


_frame_attention_jit = jax.jit(frame_attention_wgmma, static_argnames=(
    "block_kv", "stages", "approx_math", "ping_pong", "in_place", "early_release", "interpret"))
