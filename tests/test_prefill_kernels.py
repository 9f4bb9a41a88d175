"""The fused-epilogue prefill GEMM (Mosaic GPU, run in its interpret mode on the CPU) against numpy.

Several output tiles per program (3 programs, 16 tiles; chained into one pipeline a program by default), K over more
pipeline steps than are in flight, both tile walks, and each epilogue: none, bias + quick_gelu (vision.quick_gelu), SwiGLU of separate gate and up weights.
"""

import re

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from endovla_jax.model import prefill_kernels as PK

TILES = PK.GemmTiles(tile_m=64, tile_n=64, tile_k=32, stages=2, epi_m=64, grid_tile_width=2)
M, K, N = 256, 128, 512


@pytest.fixture(scope="module")
def operands():
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.standard_normal((M, K)), jnp.bfloat16)
  w = jnp.asarray(rng.standard_normal((K, N)) * K ** -0.5, jnp.bfloat16)
  b = jnp.asarray(rng.standard_normal(N) * 0.5, jnp.bfloat16)
  return x, w, b


def f32(a):
  return np.asarray(a, np.float32)


def assert_close(out, ref):
  """Within the bf16 rounding of the output (the kernel accumulates in f32, as numpy does here)."""
  out = f32(out)
  assert out.shape == ref.shape
  np.testing.assert_allclose(out, ref, rtol=8e-3, atol=8e-3 * np.abs(ref).max())


@pytest.mark.parametrize("grid_minor,chain_tiles", [("m", True), ("n", True), ("m", False)])
def test_plain_gemm_over_many_tiles(operands, grid_minor, chain_tiles):
  """Each program's 5-6 tiles as one chained pipeline (START, STEADY..., STOP) or one pipeline a tile."""
  x, w, _ = operands
  tiles = PK.GemmTiles(**{**TILES.__dict__, "grid_minor": grid_minor, "chain_tiles": chain_tiles})
  out = PK.fused_matmul(x, w, tiles=tiles, num_programs=3, interpret=PK.interpret_params())
  assert_close(out, f32(x) @ f32(w))


@pytest.mark.parametrize("chain_tiles", [True, False])
def test_k_splits_write_each_k_range_product(operands, chain_tiles):
  """k_splits=2 (split-K): a (2, M, N) float32 output whose [s] is x @ w over K range s (each checked on its own,
  so a range read twice or a split written to the wrong slot fails), over 16 tiles a split on 3 programs."""
  x, w, _ = operands
  tiles = PK.GemmTiles(**{**TILES.__dict__, "k_splits": 2, "chain_tiles": chain_tiles})
  out = PK.fused_matmul(x, w, tiles=tiles, num_programs=3, interpret=PK.interpret_params())
  assert out.shape == (2, M, N) and out.dtype == jnp.float32
  half = K // 2
  for s in range(2):
    ref = f32(x[:, s * half:(s + 1) * half]) @ f32(w[s * half:(s + 1) * half])
    np.testing.assert_allclose(f32(out[s]), ref, rtol=1e-4, atol=1e-4 * np.abs(ref).max())
  with pytest.raises(ValueError, match="k_splits=2 takes a plain GEMM"):
    PK.fused_matmul(x, w, epilogue="quick_gelu", tiles=tiles)
  with pytest.raises(ValueError, match="multiple of k_splits x tile_k=96"):
    PK.fused_matmul(x, w, tiles=PK.GemmTiles(**{**TILES.__dict__, "k_splits": 3}))
  with pytest.raises(ValueError, match="k_splits=0, expected 1 or more"):
    PK.fused_matmul(x, w, tiles=PK.GemmTiles(**{**TILES.__dict__, "k_splits": 0}))


@pytest.mark.parametrize("bias_via_smem", [True, False])
def test_bias_and_quick_gelu(operands, bias_via_smem):
  """The bias by TMA into SMEM (tiles one pipeline each) or read from GMEM in the epilogue (tiles chained)."""
  x, w, b = operands
  tiles = PK.GemmTiles(**{**TILES.__dict__, "bias_via_smem": bias_via_smem})
  out = PK.fused_matmul(x, w, b, epilogue="quick_gelu", tiles=tiles, num_programs=3, interpret=PK.interpret_params())
  y = f32(x) @ f32(w) + f32(b)
  assert_close(out, y / (1 + np.exp(-1.702 * y)))


def test_swiglu_of_gate_and_up(operands):
  x, w, _ = operands
  gate, up = w[:, :N // 2], w[:, N // 2:]  # 256 hidden columns: 8 tiles of 32 per warpgroup
  out = PK.fused_matmul(x, gate, up_kn=up, epilogue="swiglu", tiles=TILES, num_programs=3,
                        interpret=PK.interpret_params())
  g, u = f32(x) @ f32(gate), f32(x) @ f32(up)
  assert_close(out, g / (1 + np.exp(-g)) * u)


@pytest.mark.parametrize("epilogue", ["none", "swiglu"])
def test_rows_past_the_last_full_tile(operands, epilogue):
  """200 rows (3 full 64-row tiles + 8): the last tile starts 64 rows before the end, overlapping the third; every
  row, the overlap's included, is right, and so are the first rows (a tile that ran past the end, or a last tile
  that did not move back, would leave rows 192-199 unwritten or write beyond them)."""
  x, w, _ = operands
  x = x[:200]
  if epilogue == "swiglu":
    gate, up = w[:, :N // 2], w[:, N // 2:]
    out = PK.fused_matmul(x, gate, up_kn=up, epilogue="swiglu", tiles=TILES, num_programs=3,
                          interpret=PK.interpret_params())
    g, u = f32(x) @ f32(gate), f32(x) @ f32(up)
    ref = g / (1 + np.exp(-g)) * u
  else:
    out = PK.fused_matmul(x, w, tiles=TILES, num_programs=3, interpret=PK.interpret_params())
    ref = f32(x) @ f32(w)
  assert_close(out, ref)


def test_bad_shapes_and_epilogues_are_named():
  x = jnp.zeros((100, 64), jnp.bfloat16)
  w = jnp.zeros((64, 256), jnp.bfloat16)
  with pytest.raises(ValueError, match="M=100 must be a multiple of 8"):
    PK.fused_matmul(x, w, tiles=TILES)
  with pytest.raises(ValueError, match="M=56 must be a multiple of 8 and at least tile_m=64"):
    PK.fused_matmul(x[:56], w, tiles=TILES)
  with pytest.raises(ValueError, match="epilogue='gelu'"):
    PK.fused_matmul(x[:64], w, epilogue="gelu", tiles=TILES)
  with pytest.raises(ValueError, match="bias"):
    PK.fused_matmul(x[:64], w, jnp.zeros((3,), jnp.bfloat16), tiles=TILES)
  with pytest.raises(ValueError, match="up projection as up_kn"):
    PK.fused_matmul(x[:64], w, epilogue="swiglu", tiles=TILES)
  with pytest.raises(ValueError, match="up projection as up_kn"):
    PK.fused_matmul(x[:64], w, up_kn=w, tiles=TILES)
  with pytest.raises(ValueError, match="do not multiply"):
    PK.fused_matmul(x[:64], w, up_kn=w[:, :128], epilogue="swiglu", tiles=TILES)


def fused_and_xla(monkeypatch, module, x):
  """`module` (kernels="mosaic") and a copy with the same weights on XLA's form, both on x, with the kernel
  interpreted at TILES from 100 rows: (fused output, XLA output, row x width of each `fused_linear` call)."""
  from flax import nnx

  monkeypatch.setattr(PK, "MODEL_TILES", TILES)
  monkeypatch.setattr(PK, "INTERPRET", PK.interpret_params())
  monkeypatch.setattr(PK, "MIN_ROWS", 100)
  graphdef, state = nnx.split(module)
  plain = nnx.merge(graphdef, state)
  plain.kernels = "xla"
  calls = []
  real = PK.fused_linear
  monkeypatch.setattr(PK, "fused_linear", lambda *a, **kw: calls.append(a[0].shape) or real(*a, **kw))
  out, ref = module(x), plain(x)
  assert out.shape == ref.shape
  np.testing.assert_allclose(f32(out), f32(ref), rtol=3e-2, atol=3e-2 * float(np.abs(f32(ref)).max()))
  return out, ref, calls


def test_vision_mlp_takes_the_fused_kernel_from_min_rows(monkeypatch):
  """The model's VisionMlp with kernels="mosaic": fc1 + bias + quick_gelu in the kernel over the stacked layout's
  rows (160: two full tiles and a last one moved back) equals the XLA form with the same weights; below MIN_ROWS, or with a
  LoRA adapter on fc1, it stays on XLA's form, unless SMALL_PREFILL (switch smallprefill) takes rows from
  SMALL_MIN_ROWS."""
  from flax import nnx

  from endovla_jax.model import decode_kernels, vision
  from endovla_jax.model.config import Qwen2VLConfig, VisionConfig
  from endovla_jax.model.layers import LoRA

  cfg = VisionConfig(depth=1, embed_dim=64, num_heads=4, mlp_ratio=4)
  fused = vision.VisionMlp(cfg, dtype=jnp.bfloat16, param_dtype=jnp.float32, rngs=nnx.Rngs(0), kernels="mosaic")
  fused.fc1.bias[...] = 0.5 * jax.random.normal(jax.random.key(1), fused.fc1.bias.shape)
  x = jax.random.normal(jax.random.key(2), (2, 80, 64), jnp.float32).astype(jnp.bfloat16)  # 160 rows
  out, _, calls = fused_and_xla(monkeypatch, fused, x)
  assert calls == [(160, 64)] and out.shape == (2, 80, 64)
  fused(x[:1])  # 80 rows < MIN_ROWS: XLA's form
  assert len(calls) == 1
  monkeypatch.setattr(PK, "SMALL_MIN_ROWS", 64)
  monkeypatch.setattr(PK, "SMALL_PREFILL_TILES", TILES)
  with decode_kernels.switched("smallprefill"):  # batch 1's rows from SMALL_MIN_ROWS: the kernel at small tiles
    one_frame = fused(x[:1])
  assert calls[1:] == [(80, 64)]
  np.testing.assert_allclose(f32(one_frame), f32(out[:1]), rtol=1e-2, atol=1e-2 * float(np.abs(f32(out)).max()))
  fused(x[:1])  # the switch is off again
  assert len(calls) == 2
  fused.fc1.lora = LoRA(64, 256, rank=2, alpha=4.0, rngs=nnx.Rngs(3))
  fused(x)  # LoRA on fc1: XLA's form (its delta is added to fc1's output)
  assert len(calls) == 2
  with pytest.raises(ValueError, match="prefill_kernels='mosaic' needs a bfloat16"):
    Qwen2VLConfig(dtype="float32", prefill_kernels="mosaic")


def test_decoder_mlp_takes_the_fused_swiglu_from_min_rows(monkeypatch):
  """The decoder's Mlp with kernels="mosaic": gate, up and SwiGLU in the kernel, then XLA's down projection,
  equals the XLA form with the same weights; below MIN_ROWS it stays on XLA's form, SMALL_PREFILL or not."""
  from flax import nnx

  from endovla_jax.model import decode_kernels, text
  from endovla_jax.model.config import TextConfig

  cfg = TextConfig(hidden_size=64, intermediate_size=128, num_layers=1, num_heads=4, num_kv_heads=2,
                   mrope_section=(2, 3, 3))
  fused = text.Mlp(cfg, dtype=jnp.bfloat16, param_dtype=jnp.float32, rngs=nnx.Rngs(0), kernels="mosaic")
  for p in (fused.gate_proj, fused.up_proj):
    p.kernel[...] = p.kernel[...] * 8.0  # activations of order 1, so that SwiGLU's curve is exercised
  x = jax.random.normal(jax.random.key(2), (2, 70, 64), jnp.float32).astype(jnp.bfloat16)  # 140 rows
  _, _, calls = fused_and_xla(monkeypatch, fused, x)
  assert calls == [(140, 64)]
  monkeypatch.setattr(PK, "SMALL_MIN_ROWS", 64)
  with decode_kernels.switched("smallprefill"):  # batch 1's small tiles are the ViT fc1's alone (SwiGLU lost)
    fused(x[:1])
  assert len(calls) == 1


def test_batched_decode_step_mlp_takes_the_fused_swiglu(monkeypatch):
  """decode_kernels.MOSAIC_STEP_MLP (on; switch stepmlpxla: off): a batched decode step's 16 rows (a tile's 64
  after padding, with STEP_TILES) through the kernel equal XLA's form; at 4 rows (batch 1's step), or switched
  off, XLA's form."""
  import dataclasses

  from flax import nnx

  from endovla_jax.model import decode_kernels, text
  from endovla_jax.model.config import TextConfig

  cfg = TextConfig(hidden_size=64, intermediate_size=128, num_layers=1, num_heads=4, num_kv_heads=2,
                   mrope_section=(2, 3, 3))
  fused = text.Mlp(cfg, dtype=jnp.bfloat16, param_dtype=jnp.float32, rngs=nnx.Rngs(0), kernels="mosaic")
  for p in (fused.gate_proj, fused.up_proj):
    p.kernel[...] = p.kernel[...] * 8.0
  x = jax.random.normal(jax.random.key(3), (16, 1, 64), jnp.float32).astype(jnp.bfloat16)
  monkeypatch.setattr(PK, "STEP_TILES", dataclasses.replace(TILES, tile_n=128))  # one tile: 128 gate columns
  _, _, calls = fused_and_xla(monkeypatch, fused, x)
  assert calls == [(16, 64)]
  fused(x[:4])
  assert len(calls) == 1
  with decode_kernels.switched("stepmlpxla"):
    fused(x)
  assert len(calls) == 1


@pytest.mark.parametrize("epilogue", ["quick_gelu", "swiglu"])
def test_fused_linear_pads_rows_and_differentiates_as_its_reference(operands, monkeypatch, epilogue):
  """Any row count (here 100: padded to 104 and sliced back), and gradients through the custom VJP (for every
  operand) equal those of the XLA reference (a training step may run through the kernel)."""
  monkeypatch.setattr(PK, "MODEL_TILES", TILES)
  monkeypatch.setattr(PK, "INTERPRET", PK.interpret_params())
  x, w, b = operands
  x = x[:100]
  if epilogue == "swiglu":  # operands: x, gate, up
    operands = (x, w[:, :N // 2], w[:, N // 2:])
    fused = lambda x, g, u: PK.fused_linear(x, g, up_kn=u, epilogue="swiglu")  # noqa: E731
    ref = lambda x, g, u: PK.reference(x, g, None, u, epilogue="swiglu")  # noqa: E731
  else:  # operands: x, w, bias
    operands = (x, w, b)
    fused = lambda x, w, b: PK.fused_linear(x, w, b, epilogue="quick_gelu")  # noqa: E731
    ref = lambda x, w, b: PK.reference(x, w, b, epilogue="quick_gelu")  # noqa: E731
  out = fused(*operands)
  assert_close(out, f32(ref(*operands)))
  cot = jnp.asarray(np.random.default_rng(1).standard_normal(out.shape), jnp.bfloat16)
  loss = lambda f: lambda *a: jnp.sum(f(*a).astype(jnp.float32) * cot)  # noqa: E731
  grads = jax.grad(loss(fused), argnums=(0, 1, 2))(*operands)
  ref_grads = jax.grad(loss(ref), argnums=(0, 1, 2))(*operands)
  for g, r in zip(grads, ref_grads):
    np.testing.assert_array_equal(f32(g), f32(r))


def test_model_config_reaches_both_towers_mlps():
  """`Qwen2VLConfig.prefill_kernels` reaches every ViT block's and decoder layer's MLP (shapes only, no compute)."""
  from flax import nnx

  from endovla_jax.model.config import Qwen2VLConfig, TextConfig, VisionConfig
  from endovla_jax.model.qwen2vl import Qwen2VL

  base = Qwen2VLConfig(dtype="bfloat16", text=TextConfig(vocab_size=64, hidden_size=64, intermediate_size=128,
                                                         num_layers=2, num_heads=4, num_kv_heads=2,
                                                         mrope_section=(2, 3, 3)),
                       vision=VisionConfig(depth=2, embed_dim=64, num_heads=4, out_hidden_size=64))
  for kernels in ("xla", "mosaic"):
    model = nnx.eval_shape(lambda: Qwen2VL(base.replace(prefill_kernels=kernels), rngs=nnx.Rngs(0)))
    assert {b.mlp.kernels for b in model.visual.blocks} == {kernels}
    assert {layer.mlp.kernels for layer in model.language_model.layers} == {kernels}


def test_every_layer_shares_one_lowered_kernel_per_shape(monkeypatch):
  """On a GPU the model's MLPs call one jitted `fused_matmul` per shape, so a stack of layers lowers (here for
  CUDA, from this CPU) to one Mosaic GPU kernel in the module, not one a layer (the 2B: 60; their tracing and
  lowering cost ~20 s of the first call)."""
  from flax import nnx

  from endovla_jax.model import vision
  from endovla_jax.model.config import VisionConfig

  monkeypatch.setattr(PK, "MODEL_TILES", TILES)
  monkeypatch.setattr(PK, "MIN_ROWS", 100)
  monkeypatch.setattr(PK, "on_hopper", lambda: True)  # INTERPRET stays None: the GPU path
  cfg = VisionConfig(depth=1, embed_dim=64, num_heads=4, mlp_ratio=4)
  mlps = [vision.VisionMlp(cfg, dtype=jnp.bfloat16, param_dtype=jnp.float32, rngs=nnx.Rngs(i), kernels="mosaic")
          for i in range(3)]
  graphdef, states = nnx.split(nnx.List(mlps))

  def stack(states, x):
    for mlp in nnx.merge(graphdef, states):
      x = mlp(x)
    return x

  x = jax.ShapeDtypeStruct((2, 80, 64), jnp.bfloat16)
  text = jax.jit(stack).trace(states, x).lower(lowering_platforms=("cuda",)).as_text()
  assert text.count("custom_call @mosaic_gpu") == 1
  assert len(re.findall(r"call @\w*fused_matmul\w*\(", text)) == 3


ROTARY_TILES = PK.GemmTiles(tile_m=64, tile_n=32, tile_k=32, stages=2, epi_m=64, grid_tile_width=2)


def rotary_operands(rows: int, heads: int = 4, head_dim: int = 32):
  rng = np.random.default_rng(4)
  x = jnp.asarray(rng.standard_normal((rows, K)), jnp.bfloat16)
  w = jnp.asarray(rng.standard_normal((K, heads * head_dim)) * K ** -0.5, jnp.bfloat16)
  b = jnp.asarray(rng.standard_normal(heads * head_dim) * 0.5, jnp.bfloat16)
  angles = rng.uniform(-30.0, 30.0, (rows, head_dim // 2))
  return x, w, b, jnp.asarray(np.cos(angles), jnp.float32), jnp.asarray(np.sin(angles), jnp.float32)


def numpy_rotary(x, w, b, cos, sin, head_dim):
  """rotate_half's rotary (transformers' apply_rotary_pos_emb_vision) of the bf16-rounded x @ w + b, per head."""
  y = f32(jnp.asarray(f32(x) @ f32(w) + f32(b), jnp.bfloat16))
  y = y.reshape(y.shape[0], -1, head_dim)
  lo, hi = y[..., :head_dim // 2], y[..., head_dim // 2:]
  c, s = f32(cos)[:, None], f32(sin)[:, None]
  return np.concatenate([lo * c - hi * s, hi * c + lo * s], axis=-1).reshape(y.shape[0], -1)


def test_rotary_linear_rotates_each_head_pads_rows_and_differentiates_as_its_reference(monkeypatch):
  """`rotary_linear`: x @ w + b with each head's two halves rotated by cos/sin in the GEMM's epilogue ((N, K)
  weights, one head a warpgroup) equals numpy's rotate_half form, for 100 rows (padded to 104 and sliced back);
  its gradients (custom VJP) are those of `rotary_reference`."""
  monkeypatch.setattr(PK, "ROTARY_TILES", ROTARY_TILES)
  monkeypatch.setattr(PK, "INTERPRET", PK.interpret_params())
  operands = rotary_operands(100)
  out = PK.rotary_linear(*operands, head_dim=32)
  assert_close(out, numpy_rotary(*operands, 32))
  assert_close(PK.rotary_reference(*operands, 32), numpy_rotary(*operands, 32))
  cot = jnp.asarray(np.random.default_rng(1).standard_normal(out.shape), jnp.bfloat16)
  loss = lambda f: lambda *a: jnp.sum(f(*a).astype(jnp.float32) * cot)  # noqa: E731
  grads = jax.grad(loss(lambda *a: PK.rotary_linear(*a, head_dim=32)), argnums=(0, 1, 2))(*operands)
  ref_grads = jax.grad(loss(lambda *a: PK.rotary_reference(*a, 32)), argnums=(0, 1, 2))(*operands)
  for g, r in zip(grads, ref_grads):
    np.testing.assert_array_equal(f32(g), f32(r))


def test_rotary_epilogue_lowers_for_cuda_and_bad_tables_are_named(monkeypatch):
  """The GPU path (transposed wgmma operand, cos/sin read from GMEM in the product's layout, each half stored
  apart) lowers for CUDA from this CPU at the ViT's head of 80 columns; wrong tables are named."""
  monkeypatch.setattr(PK, "on_hopper", lambda: True)
  x, w, b, cos, sin = (jax.ShapeDtypeStruct(s, d) for s, d in (
      ((1568, 256), jnp.bfloat16), ((256, 1280), jnp.bfloat16), ((1280,), jnp.bfloat16),
      ((1568, 40), jnp.float32), ((1568, 40), jnp.float32)))
  fn = lambda *a: PK.rotary_linear(*a, head_dim=80)  # noqa: E731
  text = jax.jit(fn).trace(x, w, b, cos, sin).lower(lowering_platforms=("cuda",)).as_text()
  assert text.count("custom_call @mosaic_gpu") == 1
  xs, ws, bs, cs, ss = rotary_operands(64)
  with pytest.raises(ValueError, match=r"cos, sin of \(64, 16\) float32"):
    PK.fused_matmul(xs, ws.T, bs, epilogue="rotary", tiles=ROTARY_TILES, weights_nk=True, rotary=(cs[:, :8], ss))
  with pytest.raises(ValueError, match="takes rotary="):
    PK.fused_matmul(xs, ws, bs, epilogue="rotary", tiles=ROTARY_TILES)


def test_vision_attention_takes_the_rotary_gemms_with_the_switch(monkeypatch):
  """With prefill_kernels="mosaic" and ROTARY_QKV on (switch rotaryqkv), the ViT attention's q and k come from
  `rotary_linear` (two calls over the stacked layout's 160 rows) and v from a GEMM of its own: the sublayer equals
  XLA's form with the same weights; switched off, or with a LoRA adapter on qkv, XLA's form runs."""
  from flax import nnx

  from endovla_jax.model import decode_kernels, vision
  from endovla_jax.model.config import VisionConfig
  from endovla_jax.model.layers import LoRA
  from endovla_jax.model.rope import vision_cos_sin

  monkeypatch.setattr(PK, "ROTARY_TILES", ROTARY_TILES)
  monkeypatch.setattr(PK, "INTERPRET", PK.interpret_params())
  monkeypatch.setattr(PK, "MIN_ROWS", 100)
  cfg = VisionConfig(depth=1, embed_dim=64, num_heads=2, mlp_ratio=4)
  fused = vision.VisionAttention(cfg, dtype=jnp.bfloat16, param_dtype=jnp.float32, rngs=nnx.Rngs(0),
                                 kernels="mosaic")
  fused.qkv.bias[...] = 0.5 * jax.random.normal(jax.random.key(1), fused.qkv.bias.shape)
  plain = nnx.merge(*nnx.split(fused))
  plain.kernels = "xla"
  x = jax.random.normal(jax.random.key(2), (2, 80, 64), jnp.float32).astype(jnp.bfloat16)
  pos = jax.random.randint(jax.random.key(3), (2, 80, 2), 0, 28)
  cos, sin = vision_cos_sin(pos, 32, cfg.rope_theta)
  allowed = jnp.ones((2, 80, 80), bool)
  calls = []
  real = PK.rotary_linear
  monkeypatch.setattr(PK, "rotary_linear", lambda *a, **kw: calls.append(a[0].shape) or real(*a, **kw))
  with decode_kernels.switched("rotaryqkv"):
    out = fused(x, cos, sin, allowed)
  ref = plain(x, cos, sin, allowed)
  assert calls == [(160, 64)] * 2
  np.testing.assert_allclose(f32(out), f32(ref), rtol=3e-2, atol=3e-2 * float(np.abs(f32(ref)).max()))
  fused(x, cos, sin, allowed)  # the switch is off again
  fused.qkv.lora = LoRA(64, 192, rank=2, alpha=4.0, rngs=nnx.Rngs(3))
  with decode_kernels.switched("rotaryqkv"):
    fused(x, cos, sin, allowed)
  assert len(calls) == 2
