"""The ViT's self-attention over each frame's patches as one Pallas Triton flash-attention kernel (experimental).

Why: at 64 frames the ViT's 32 attention calls (64 x 784 patches x 16 heads, head_dim 80) run in cuDNN at ~250
TFLOP/s, 0.81 ms a layer on an H100 (~26 ms of the 2B's ~270 ms batch-64 call; RESULTS.md, sessions 22 and 51),
while the GEMMs around them run at 580-620. cuDNN's kernels are built for head_dim 64 / 128, and padding 80 to 96
or 128 was slower (session 22); jax's Mosaic GPU attention takes head_dim multiples of 64 only.

`frame_attention` computes softmax(q k^T / sqrt(D)) v for every (frame, head) without a mask, as
`layers.dot_product_attention(q, k, v, None)` does on the stacked layout (I, P, H, D). One program per (frame,
head, block of block_q queries) runs an online softmax in float32 over blocks of block_k keys. The head dimension
is split into power-of-two parts (80 = 64 + 16), since a Triton dot takes power-of-two shapes: q k^T is the sum of
the parts' products and each part of the output has a dot of its own. Nothing is padded in memory.
P need not be a multiple of the blocks: the last query block starts block_q rows before the end (it recomputes
rows of the block before it, and writes the same values), and the last key block starts block_k keys before the
end with the keys that the block before it covered masked. So every load stays in bounds, on a GPU and in
Pallas' interpreter alike.

Timed on an H200 (session 52, `gpu_all.sh` part 36), it is slower than cuDNN where it matters. Alone at 64
frames (`prefill_forms.py --parts attention`): 0.922 ms a layer at the default blocks (219 TFLOP/s) against
cuDNN's 0.817 (247); blocks 64 / 64 with 4 warps 1.098, 128 / 128 with 8 warps 1.146. At one frame 0.051-0.058 ms
against 0.060. End to end (`latency.py --decode-kernels auto,auto+vitpallas`, same tokens): 2B 64 x 20 238.1 ->
233.5 frames/s; at batch 1 with blocks 128 / 128 and 8 warps, 1 x 6 65.5 -> 65.2 and 1 x 20 28.1-28.2 either way.
So FRAME_ATTENTION (switch "vitpallas") is off; on, a model with attention="cudnn" runs its ViT's stacked attention
through it (`vision.VisionAttention`). Kept as the starting point for a faster form (its 16-column dots are the
likely cost). Its backward pass is the model's XLA attention. Tests: tests/test_vision_kernels.py (interpreted,
against numpy and the model's XLA form).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

F32 = jnp.float32
_LOG2E = math.log2(math.e)
# Whether a model with attention="cudnn" runs its ViT's stacked attention (frames of one size, no mask) through
# `model_attention` instead of cuDNN. Read at trace time (decode-kernel switch "vitpallas"). Off: slower than
# cuDNN on an H200 (session 52, the module's docstring).
FRAME_ATTENTION = False


def head_parts(head_dim: int) -> tuple[tuple[int, int], ...]:
  """(offset, width) of the power-of-two parts of `head_dim`, widest first, each at least 16 (a dot's minimum):
  80 -> ((0, 64), (64, 16))."""
  if head_dim % 16 or head_dim <= 0:
    raise ValueError(f"frame_attention: head_dim={head_dim}, expected a positive multiple of 16")
  parts, offset = [], 0
  for bit in reversed(range(head_dim.bit_length())):
    width = 1 << bit
    if head_dim - offset >= width >= 16:
      parts.append((offset, width))
      offset += width
  return tuple(parts)


def _kernel(q_ref, k_ref, v_ref, o_ref, *, block_q: int, block_k: int, parts, scale: float):
  i, h, qb = pl.program_id(0), pl.program_id(1), pl.program_id(2)
  length = q_ref.shape[1]
  q_rows = pl.ds(jnp.minimum(qb * block_q, length - block_q), block_q)  # the last block ends at the end
  qs = [q_ref[i, q_rows, h, pl.ds(c, w)] for c, w in parts]
  exact = dict(allow_tf32=False) if q_ref.dtype == F32 else {}  # float32 inputs: float32 products, not TF32

  def step(j, carry):
    accs, top, total = carry
    start = jnp.minimum(j * block_k, length - block_k)
    keys = pl.ds(start, block_k)
    fresh = start + jnp.arange(block_k) >= j * block_k  # the last block's keys that the one before it did not cover
    scores = sum(pl_triton.dot(qp, k_ref[i, keys, h, pl.ds(c, w)], trans_b=True, **exact)
                 for qp, (c, w) in zip(qs, parts))
    # the scale and log2(e) on the float32 scores (exp2 below; q scaled in bf16 would round once more)
    scores = jnp.where(fresh[None, :], scores * (scale * _LOG2E), -jnp.inf)
    new_top = jnp.maximum(top, jnp.max(scores, axis=1))
    p = jnp.exp2(scores - new_top[:, None])
    rescale = jnp.exp2(top - new_top)
    p16 = p.astype(v_ref.dtype)
    accs = tuple(acc * rescale[:, None] + pl_triton.dot(p16, v_ref[i, keys, h, pl.ds(c, w)], **exact)
                 for acc, (c, w) in zip(accs, parts))
    return accs, new_top, total * rescale + jnp.sum(p, axis=1)

  init = (tuple(jnp.zeros((block_q, w), F32) for _, w in parts), jnp.full((block_q,), -jnp.inf, F32),
          jnp.zeros((block_q,), F32))
  accs, _, total = jax.lax.fori_loop(0, pl.cdiv(length, block_k), step, init)
  for acc, (c, w) in zip(accs, parts):
    o_ref[i, q_rows, h, pl.ds(c, w)] = (acc / total[:, None]).astype(o_ref.dtype)


def model_attention(q_iphd: jax.Array, k_iphd: jax.Array, v_iphd: jax.Array) -> jax.Array | None:
  """`frame_attention` with its default blocks, or the largest power of two within P where P is shorter; None
  for fewer than 16 patches or under a sharding plan (a kernel call is one device's): the caller's form runs."""
  from endovla_jax.sharding import active_plan
  length = q_iphd.shape[1]
  if length < 16 or active_plan() is not None:
    return None
  fit = 1 << (length.bit_length() - 1)
  return frame_attention(q_iphd, k_iphd, v_iphd, block_q=min(128, fit), block_k=min(64, fit))


def frame_attention(q_iphd: jax.Array, k_iphd: jax.Array, v_iphd: jax.Array, *, block_q: int = 128,
                    block_k: int = 64, warps: int = 8, stages: int = 3, interpret: bool | None = None) -> jax.Array:
  """(I, P, H, D) softmax attention of each frame's P patches over themselves, per head, no mask (the ViT's
  stacked layout): (I, P, H, D) in the inputs' dtype, float32 sums. block_q / block_k: powers of two, at least 16
  and at most P. interpret: Pallas' interpreter (None: where the default backend is not a GPU).
  Differentiable: the backward pass is that of `layers.dot_product_attention`'s XLA form, so a training step may
  run through it."""
  return _frame_attention(q_iphd, k_iphd, v_iphd, block_q, block_k, warps, stages, interpret)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5, 6, 7))
def _frame_attention(q_iphd, k_iphd, v_iphd, block_q, block_k, warps, stages, interpret):
  return _frame_attention_call(q_iphd, k_iphd, v_iphd, block_q=block_q, block_k=block_k, warps=warps,
                               stages=stages, interpret=interpret)


def _frame_attention_fwd(q_iphd, k_iphd, v_iphd, block_q, block_k, warps, stages, interpret):
  out = _frame_attention(q_iphd, k_iphd, v_iphd, block_q, block_k, warps, stages, interpret)
  return out, (q_iphd, k_iphd, v_iphd)


def xla_attention_grads(operands, cotangent):
  """The gradients of (q, k, v) through the model's own XLA attention (layers.dot_product_attention, no mask): the
  backward pass of the ViT attention kernels, so their gradients are those of the XLA form."""
  from endovla_jax.model.layers import dot_product_attention
  return jax.vjp(lambda q, k, v: dot_product_attention(q, k, v, None, impl="xla"), *operands)[1](cotangent)


def _frame_attention_bwd(block_q, block_k, warps, stages, interpret, operands, cotangent):
  return xla_attention_grads(operands, cotangent)


_frame_attention.defvjp(_frame_attention_fwd, _frame_attention_bwd)


def _frame_attention_call(q_iphd: jax.Array, k_iphd: jax.Array, v_iphd: jax.Array, *, block_q: int, block_k: int,
                          warps: int, stages: int, interpret: bool | None) -> jax.Array:
  if not (q_iphd.shape == k_iphd.shape == v_iphd.shape) or q_iphd.ndim != 4:
    raise ValueError(f"frame_attention: q {q_iphd.shape}, k {k_iphd.shape}, v {v_iphd.shape}; expected three "
                     "(frames, patches, heads, head_dim) arrays of one shape")
  if not (q_iphd.dtype == k_iphd.dtype == v_iphd.dtype):
    raise ValueError(f"frame_attention: dtypes {q_iphd.dtype} / {k_iphd.dtype} / {v_iphd.dtype} differ")
  frames, length, heads, head_dim = q_iphd.shape
  for name, block in (("block_q", block_q), ("block_k", block_k)):
    if block < 16 or block & (block - 1) or block > length:
      raise ValueError(f"frame_attention: {name}={block}, expected a power of two from 16 to the {length} patches")
  kernel = functools.partial(_kernel, block_q=block_q, block_k=block_k, parts=head_parts(head_dim),
                             scale=head_dim ** -0.5)
  whole = pl.BlockSpec(memory_space=pl.ANY)
  if interpret is None:
    interpret = jax.default_backend() != "gpu"
  return pl.pallas_call(
      kernel, out_shape=jax.ShapeDtypeStruct(q_iphd.shape, q_iphd.dtype),
      grid=(frames, heads, pl.cdiv(length, block_q)), in_specs=[whole] * 3, out_specs=whole,
      name="frame_attention", interpret=interpret,
      compiler_params=pl_triton.CompilerParams(num_warps=warps, num_stages=stages))(q_iphd, k_iphd, v_iphd)
