"""The ViT attention kernels (vision_kernels.frame_attention: Pallas Triton in Pallas' interpreter; vision_mosaic:
Mosaic GPU in its interpret mode) on the CPU against numpy's attention."""

import functools
import re

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from endovla_jax.model import vision_kernels as VK
from endovla_jax.model.layers import dot_product_attention


def numpy_attention(q, k, v):
  """Per frame and head, softmax(q k^T / sqrt(D)) v in float64."""
  q, k, v = (np.asarray(t, np.float64) for t in (q, k, v))
  scores = np.einsum("iphd,ishd->ihps", q, k) / np.sqrt(q.shape[-1])
  p = np.exp(scores - scores.max(-1, keepdims=True))
  return np.einsum("ihps,ishd->iphd", p / p.sum(-1, keepdims=True), v)


def operands(shape, dtype, seed=0):
  keys = jax.random.split(jax.random.key(seed), 3)
  return [(2.0 * jax.random.normal(key, shape, jnp.float32)).astype(dtype) for key in keys]


def cudnn_and_xla_attention(*, embed_dim: int, num_heads: int, dtype):
  """A one-layer ViT attention with attention="cudnn" (where the kernels' switches apply) and a copy with the same
  weights on the XLA form (the reference)."""
  from flax import nnx

  from endovla_jax.model import vision
  from endovla_jax.model.config import VisionConfig

  cfg = VisionConfig(depth=1, embed_dim=embed_dim, num_heads=num_heads, mlp_ratio=4)
  fused = vision.VisionAttention(cfg, dtype=dtype, param_dtype=jnp.float32, rngs=nnx.Rngs(0), attention="cudnn")
  graphdef, state = nnx.split(fused)
  plain = nnx.merge(graphdef, state)
  plain.attention = "xla"
  return fused, plain


def test_head_parts_are_powers_of_two_from_16():
  assert VK.head_parts(80) == ((0, 64), (64, 16))
  assert VK.head_parts(128) == ((0, 128),)
  assert VK.head_parts(112) == ((0, 64), (64, 32), (96, 16))
  with pytest.raises(ValueError, match="multiple of 16"):
    VK.head_parts(72)


@pytest.mark.parametrize("shape,block_q,block_k", [
    ((2, 40, 2, 80), 16, 16),   # the ViT's head_dim in two parts; 40 patches: both last blocks moved back
    ((1, 48, 3, 48), 32, 16),   # three query blocks' worth with overlap, three parts
    ((1, 32, 1, 64), 32, 32),   # one block each way, one part
])
def test_frame_attention_matches_numpy_in_float32(shape, block_q, block_k):
  q, k, v = operands(shape, jnp.float32)
  out = VK.frame_attention(q, k, v, block_q=block_q, block_k=block_k)
  assert out.shape == shape and out.dtype == jnp.float32
  np.testing.assert_allclose(np.asarray(out), numpy_attention(q, k, v), atol=2e-5, rtol=2e-5)


def test_frame_attention_in_bfloat16_is_as_close_as_xla_form():
  """bf16 inputs: within twice the error of the model's XLA attention (fp32 scores, bf16 probabilities)."""
  q, k, v = operands((2, 40, 2, 80), jnp.bfloat16, seed=1)
  ref = numpy_attention(q, k, v)
  out = VK.frame_attention(q, k, v, block_q=16, block_k=16)
  assert out.dtype == jnp.bfloat16
  kernel_err = np.abs(np.asarray(out, np.float64) - ref).max()
  xla_err = np.abs(np.asarray(dot_product_attention(q, k, v, None, impl="xla"), np.float64) - ref).max()
  assert kernel_err <= 2 * xla_err + 1e-3, (kernel_err, xla_err)


def test_bad_inputs_are_named():
  q, k, v = operands((1, 32, 1, 80), jnp.float32)
  with pytest.raises(ValueError, match="of one shape"):
    VK.frame_attention(q, k[:, :16], v)
  with pytest.raises(ValueError, match="dtypes"):
    VK.frame_attention(q, k.astype(jnp.bfloat16), v)
  with pytest.raises(ValueError, match="block_q=48"):
    VK.frame_attention(q, k, v, block_q=48)
  with pytest.raises(ValueError, match="block_k=64, expected a power of two from 16 to the 32 patches"):
    VK.frame_attention(q, k, v, block_q=32, block_k=64)


def test_frame_attention_lowers_to_one_triton_kernel_at_the_vits_shape():
  """At the 2B's 64 frames x 784 patches x 16 heads x 80 (lowered for CUDA here, no GPU needed)."""
  s = jax.ShapeDtypeStruct((64, 784, 16, 80), jnp.bfloat16)
  text = jax.jit(lambda q, k, v: VK.frame_attention(q, k, v, interpret=False)).trace(s, s, s).lower(
      lowering_platforms=("cuda",)).as_text()
  assert text.count("__gpu$xla.gpu.triton") == 1, text[:3000]


def test_vision_attention_takes_the_kernel_with_its_switch_values_and_gradients():
  """A stacked ViT attention (attention="cudnn") under switch vitpallas equals the XLA form's output with the same
  weights, and its gradient (the kernel's backward is XLA's reference); without the switch it would call cuDNN."""
  from endovla_jax.model import decode_kernels
  from endovla_jax.model.rope import vision_cos_sin

  fused, plain = cudnn_and_xla_attention(embed_dim=64, num_heads=4, dtype=jnp.float32)
  frames, patches = 2, 24
  x = jax.random.normal(jax.random.key(4), (frames, patches, 64), jnp.float32)
  pos = np.stack(np.meshgrid(np.arange(4), np.arange(6), indexing="ij"), -1).reshape(-1, 2)
  cos, sin = vision_cos_sin(jnp.asarray(np.tile(pos[None], (frames, 1, 1))), 64 // 4, 10000.0)
  allowed = jnp.ones((frames, patches, patches), bool)
  calls = []
  real = VK.frame_attention
  loss = lambda module, x: jnp.sum(module(x, cos, sin, allowed) ** 2)  # noqa: E731
  with decode_kernels.switched("vitpallas"), pytest.MonkeyPatch.context() as mp:
    mp.setattr(VK, "frame_attention", lambda *a, **kw: calls.append(kw) or real(*a, **kw))
    out = fused(x, cos, sin, allowed)
    grad = jax.grad(lambda x: loss(fused, x))(x)
  assert calls and calls[0]["block_q"] == calls[0]["block_k"] == 16  # 24 patches: blocks of 16, the last moved back
  assert not VK.FRAME_ATTENTION  # the switch is back off
  np.testing.assert_allclose(np.asarray(out), np.asarray(plain(x, cos, sin, allowed)), atol=2e-5, rtol=2e-5)
  np.testing.assert_allclose(np.asarray(grad), np.asarray(jax.grad(lambda x: loss(plain, x))(x)), atol=1e-4,
                             rtol=1e-4)


def test_wgmma_frame_attention_equals_numpy_with_its_last_query_block_moved_back():
  """vision_mosaic.frame_attention_wgmma (Mosaic GPU interpret mode: the pipeline over key / value blocks, the
  online softmax, the output store) at head_dim 80 over 224 patches (2 key blocks of 112; query blocks at 0 and
  96, overlapping), against numpy; its errors name the shape; off a Hopper GPU `model_attention` declines."""
  from endovla_jax.model import prefill_kernels as PK
  from endovla_jax.model import vision_mosaic as VM

  q, k, v = operands((1, 224, 2, 80), jnp.bfloat16, seed=3)
  out = VM.frame_attention_wgmma(q, k, v, interpret=PK.interpret_params())
  ref = numpy_attention(q, k, v)
  np.testing.assert_allclose(np.asarray(out, np.float32), ref, rtol=2e-2, atol=2e-2 * np.abs(ref).max())
  with pytest.raises(ValueError, match="P=200 must be a multiple of block_kv=112"):
    VM.frame_attention_wgmma(q[:, :200], k[:, :200], v[:, :200])
  with pytest.raises(ValueError, match="expected bfloat16 or float16"):
    VM.frame_attention_wgmma(*(t.astype(jnp.float32) for t in (q, k, v)))
  assert VM.model_attention(q, k, v) is None  # this CPU is no Hopper GPU


@pytest.mark.parametrize("options", [{}, dict(stages=3, approx_math=True, ping_pong=True, in_place=True,
                                              early_release=True)], ids=["plain", "all_options"])
def test_wgmma_frame_attention_lowers_to_one_mosaic_kernel_at_the_vits_shape(options):
  """With its wgmma products (q k^T with K = 80 from a transposed SMEM tile, p v with N = 80), lowered for CUDA;
  also with the GPU path's scheduling options (turn-taking barrier, in-place accumulator, manual slot release)."""
  from endovla_jax.model import vision_mosaic as VM

  s = jax.ShapeDtypeStruct((64, 784, 16, 80), jnp.bfloat16)
  attention = functools.partial(VM.frame_attention_wgmma, **options)
  text = jax.jit(attention).trace(s, s, s).lower(lowering_platforms=("cuda",)).as_text()
  assert text.count("custom_call @mosaic_gpu") == 1, text[:3000]


def test_vision_attention_takes_the_wgmma_kernel_with_its_switch_values_and_gradients(monkeypatch):
  """A stacked bf16 ViT attention (attention="cudnn", head_dim 80, 224 patches) under switch vitwgmma runs
  `frame_attention_wgmma` (interpreted) and equals the XLA form's output with the same weights, and its gradient
  (the kernel's backward is XLA's)."""
  from endovla_jax.model import decode_kernels
  from endovla_jax.model import prefill_kernels as PK
  from endovla_jax.model import vision_mosaic as VM
  from endovla_jax.model.rope import vision_cos_sin

  fused, plain = cudnn_and_xla_attention(embed_dim=160, num_heads=2, dtype=jnp.bfloat16)
  x = jax.random.normal(jax.random.key(5), (1, 224, 160), jnp.float32).astype(jnp.bfloat16)
  pos = np.stack(np.meshgrid(np.arange(14), np.arange(16), indexing="ij"), -1).reshape(1, -1, 2)
  cos, sin = vision_cos_sin(jnp.asarray(pos), 80, 10000.0)
  allowed = jnp.ones((1, 224, 224), bool)
  calls = []
  real = VM.frame_attention_wgmma
  monkeypatch.setattr(VM, "INTERPRET", PK.interpret_params())
  monkeypatch.setattr(VM, "frame_attention_wgmma", lambda *a, **kw: calls.append(a[0].shape) or real(*a, **kw))

  def loss_and_out(module, x):
    out = module(x, cos, sin, allowed).astype(jnp.float32)
    return jnp.sum(out ** 2), out
  with decode_kernels.switched("vitwgmma"):
    (_, out), grad = jax.value_and_grad(lambda x: loss_and_out(fused, x), has_aux=True)(x)
  assert calls == [(1, 224, 2, 80)] and VM.FRAME_ATTENTION == "sampling"  # the kernel ran once; the switch is back
  (_, ref), ref_grad = jax.value_and_grad(lambda x: loss_and_out(plain, x), has_aux=True)(x)
  scale = float(np.abs(np.asarray(ref)).max())
  np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=3e-2 * scale, rtol=3e-2)
  np.testing.assert_allclose(np.asarray(grad), np.asarray(ref_grad), atol=5e-2 * float(np.abs(ref_grad).max()),
                             rtol=5e-2)


def test_sampler_traces_take_the_wgmma_kernel_from_min_frames_one_kernel_for_all_layers(monkeypatch):
  """By default (FRAME_ATTENTION="sampling") the wgmma kernel is for a Sampler's traces of the tower
  (`sampling.encode_images` marks them) from MIN_FRAMES frames: there a stack of three cudnn-attention layers lowers
  for CUDA (from this CPU) to one shared Mosaic GPU kernel; training's traces, fewer frames and switch vitcudnn
  keep cuDNN; switch vitwgmma takes it everywhere."""
  from flax import nnx

  from endovla_jax.model import decode_kernels, sampling, vision
  from endovla_jax.model import prefill_kernels as PK
  from endovla_jax.model import vision_mosaic as VM
  from endovla_jax.model.config import VisionConfig

  assert VM.FRAME_ATTENTION == "sampling" and not VM.wanted(64)  # outside a Sampler: training, evaluation
  with VM.sampling_trace():
    assert VM.wanted(VM.MIN_FRAMES) and not VM.wanted(VM.MIN_FRAMES - 1)
    with decode_kernels.switched("vitcudnn"):
      assert not VM.wanted(64)
  with decode_kernels.switched("vitwgmma"):
    assert VM.wanted(1)
  seen = []
  model = type("Tower", (), {"encode_images": lambda self, *a: seen.append(VM._IN_SAMPLER)})()
  arrays = {k: np.zeros((32, 2)) for k in ("pixel_values_np", "image_pos_hw_n2", "image_segment_n")}
  sampling.encode_images(model, arrays, 16)
  assert seen == [True] and not VM._IN_SAMPLER

  monkeypatch.setattr(PK, "on_hopper", lambda: True)  # INTERPRET stays None: the GPU path
  cfg = VisionConfig(depth=1, embed_dim=160, num_heads=2, mlp_ratio=4)
  layers = [vision.VisionAttention(cfg, dtype=jnp.bfloat16, param_dtype=jnp.float32, rngs=nnx.Rngs(i),
                                   attention="cudnn") for i in range(3)]
  graphdef, states = nnx.split(nnx.List(layers))

  def stack(states, x, cos, sin):
    for layer in nnx.merge(graphdef, states):
      x = layer(x, cos, sin, None)
    return x

  frames = VM.MIN_FRAMES
  x = jax.ShapeDtypeStruct((frames, 224, 160), jnp.bfloat16)
  cs = jax.ShapeDtypeStruct((frames, 224, 80), jnp.float32)
  with VM.sampling_trace():
    text = jax.jit(stack).trace(states, x, cs, cs).lower(lowering_platforms=("cuda",)).as_text()
  assert text.count("custom_call @mosaic_gpu") == 1
  assert len(re.findall(r"call @\w*frame_attention_wgmma\w*\(", text)) == 3
