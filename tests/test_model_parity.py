"""Parity of the Flax Qwen2-VL with transformers' PyTorch implementation (fp32, tiny random config, CPU)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from flax import nnx
from transformers import Qwen2VLConfig as HFConfig
from transformers import Qwen2VLForConditionalGeneration

from endovla_jax.model import rope
from endovla_jax.model.hf_io import load_pretrained
from endovla_jax.model.layers import LoRA
from endovla_jax.model.qwen2vl import graph_def, image_inputs
from endovla_jax.model.text import init_cache

VOCAB, IMG, VID, VS, VE, PAD = 320, 310, 311, 312, 313, 0
# Three images of two-plus sizes (patch grids t, h, w); sample 0 holds the first two.
GRIDS = np.array([[1, 4, 6], [1, 4, 4], [1, 6, 8]])


def _hf_config() -> HFConfig:
  return HFConfig(
      text_config=dict(vocab_size=VOCAB, hidden_size=128, intermediate_size=256, num_hidden_layers=3,
                       num_attention_heads=4, num_key_value_heads=2, rms_norm_eps=1e-6, pad_token_id=PAD,
                       bos_token_id=1, eos_token_id=[2, 3],
                       rope_parameters=dict(rope_type="default", rope_theta=10000.0, mrope_section=[4, 6, 6])),
      vision_config=dict(depth=2, embed_dim=64, hidden_size=128, num_heads=4, mlp_ratio=4),
      image_token_id=IMG, video_token_id=VID, vision_start_token_id=VS, vision_end_token_id=VE,
      tie_word_embeddings=False)


def _randomise(model: torch.nn.Module, seed: int = 0) -> None:
  """Weights larger than the default 0.02 init, norms away from 1, so every term matters in the comparison."""
  g = torch.Generator().manual_seed(seed)
  with torch.no_grad():
    for name, p in model.named_parameters():
      noise = torch.randn(p.shape, generator=g)
      if "norm" in name or "ln_q" in name:
        p.copy_((1.0 if name.endswith("weight") else 0.0) + 0.1 * noise)
      else:
        p.copy_(0.06 * noise)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
  path = str(tmp_path_factory.mktemp("qwen2vl_tiny"))
  torch.manual_seed(0)
  hf = Qwen2VLForConditionalGeneration(_hf_config())
  _randomise(hf)
  hf.save_pretrained(path)
  hf = Qwen2VLForConditionalGeneration.from_pretrained(path, attn_implementation="eager").eval()
  model, cfg = load_pretrained(path)
  return hf, model, cfg


def _batch(padding_side: str):
  """Two samples: [text, image 0, text, image 1, text] and [text, image 2, text], padded to one length."""
  rs = np.random.RandomState(1)
  n_tokens = GRIDS.prod(1) // 4
  text = lambda n: list(rs.randint(4, 300, n))
  image = lambda i: [VS] + [IMG] * int(n_tokens[i]) + [VE]
  rows = [text(3) + image(0) + text(2) + image(1) + text(4), text(5) + image(2) + text(3)]
  t = max(map(len, rows)) + 2  # both rows padded
  ids = np.full((2, t), PAD, np.int64)
  mask = np.zeros((2, t), np.int64)
  for i, r in enumerate(rows):
    sl = slice(t - len(r), t) if padding_side == "left" else slice(0, len(r))
    ids[i, sl], mask[i, sl] = r, 1
  pixels = rs.randn(int(GRIDS.prod(1).sum()), 1176).astype(np.float32)
  return ids, mask, pixels


def _torch_logits(hf, ids, mask, pixels):
  with torch.no_grad():
    out = hf(input_ids=torch.tensor(ids), attention_mask=torch.tensor(mask), pixel_values=torch.tensor(pixels),
             image_grid_thw=torch.tensor(GRIDS), mm_token_type_ids=torch.tensor((ids == IMG).astype(np.int64)))
  return out.logits.numpy()


@pytest.fixture(scope="module")
def jit_forward(models):
  _, model, _ = models
  graphdef, state = nnx.split(model)

  @jax.jit
  def forward(state, ids, mask, pixels, pos_hw, seg, position_ids):
    return nnx.merge(graphdef, state)(ids, mask, pixels, pos_hw, seg, position_ids)

  return lambda *args: forward(state, *args)


def _assert_close(ours, ref, where=None):
  scale = max(1.0, float(np.abs(ref).max()))
  diff = np.abs(np.asarray(ours, np.float64) - ref)
  diff = diff if where is None else diff[where]
  print(f"max abs diff {diff.max():.3e} (scale {scale:.2f})")
  assert diff.max() <= 1e-4 * scale


@pytest.fixture(scope="module")
def vision_reference(models):
  """The packed patches of `_batch`, their position inputs, and transformers' vision tower output on them."""
  hf = models[0]
  _, _, pixels = _batch("left")
  with torch.no_grad():
    ref = hf.model.visual(torch.tensor(pixels), grid_thw=torch.tensor(GRIDS))
  return pixels, image_inputs(GRIDS), ref


def test_vision_tower(models, vision_reference):
  _, model, _ = models
  pixels, inputs, ref = vision_reference
  features = model.visual.features(jnp.asarray(pixels), inputs["image_pos_hw_n2"], inputs["image_segment_n"])
  _assert_close(features, ref.last_hidden_state.numpy())
  merged = model.encode_images(jnp.asarray(pixels), inputs["image_pos_hw_n2"], inputs["image_segment_n"])
  _assert_close(merged, ref.pooler_output.numpy())


def test_vision_qkv_v_apart_matches_transformers_and_keeps_lora(models, vision_reference):
  """`vision_qkv="v_apart"` (q|k and v as two GEMMs) gives transformers' features, packed and stacked; with a
  LoRA adapter on qkv it keeps the one-GEMM form, adapter included."""
  _, model, cfg = models
  apart = nnx.merge(graph_def(cfg.replace(vision_qkv="v_apart")), nnx.state(model))
  assert {b.attn.qkv_form for b in apart.visual.blocks} == {"v_apart"}
  pixels, inputs, ref = vision_reference
  features = apart.visual.features(jnp.asarray(pixels), inputs["image_pos_hw_n2"], inputs["image_segment_n"])
  _assert_close(features, ref.last_hidden_state.numpy())
  grids = np.array([[1, 4, 6], [1, 4, 6]])
  stacked_pixels = np.random.RandomState(5).randn(2, 24, 1176).astype(np.float32)
  stacked = apart.encode_images(jnp.asarray(stacked_pixels), *image_inputs(grids, stacked=True).values())
  packed = model.encode_images(jnp.asarray(stacked_pixels.reshape(48, 1176)), *image_inputs(grids).values())
  np.testing.assert_allclose(np.asarray(stacked), np.asarray(packed), atol=1e-5)

  qkv = apart.visual.blocks[0].attn.qkv
  qkv.lora = LoRA(qkv.in_features, qkv.out_features, rank=2, alpha=4.0, rngs=nnx.Rngs(3))
  qkv.lora.lora_b.set_value(0.1 * jax.random.normal(jax.random.key(4), qkv.lora.lora_b.shape))
  with_lora = apart.encode_images(jnp.asarray(pixels), *inputs.values())
  for block in apart.visual.blocks:
    block.attn.qkv_form = "one_gemm"
  np.testing.assert_allclose(np.asarray(with_lora), np.asarray(apart.encode_images(jnp.asarray(pixels),
                                                                                   *inputs.values())), atol=1e-6)
  assert np.abs(np.asarray(with_lora) - ref.pooler_output.numpy()).max() > 1e-3  # the adapter acted
  with pytest.raises(ValueError, match="vision_qkv='two'"):
    cfg.replace(vision_qkv="two")


def test_stacked_layout_equals_packed(models):
  _, model, _ = models
  grids = np.array([[1, 4, 6], [1, 4, 6], [1, 4, 6]])
  pixels = np.random.RandomState(4).randn(72, 1176).astype(np.float32)
  packed = model.encode_images(jnp.asarray(pixels), *image_inputs(grids).values())
  stacked = model.encode_images(jnp.asarray(pixels.reshape(3, 24, 1176)), *image_inputs(grids, stacked=True).values())
  np.testing.assert_allclose(np.asarray(stacked), np.asarray(packed), atol=1e-5)


def test_vision_tower_padding_patches_do_not_leak(models):
  _, model, _ = models
  _, _, pixels = _batch("left")
  inputs = image_inputs(GRIDS)
  padded = image_inputs(GRIDS, num_patches=len(pixels) + 8)
  noise = np.random.RandomState(2).randn(8, 1176).astype(np.float32)
  a = model.encode_images(jnp.asarray(pixels), inputs["image_pos_hw_n2"], inputs["image_segment_n"])
  b = model.encode_images(jnp.asarray(np.concatenate([pixels, noise])), padded["image_pos_hw_n2"],
                          padded["image_segment_n"])
  np.testing.assert_allclose(np.asarray(b[: len(a)]), np.asarray(a), atol=1e-5)


@pytest.mark.parametrize("padding_side", ["left", "right"])
def test_rope_index(models, padding_side):
  hf, _, _ = models
  ids, mask, _ = _batch(padding_side)
  ref_pos, ref_delta = hf.model.get_rope_index(
      torch.tensor(ids), mm_token_type_ids=torch.tensor((ids == IMG).astype(np.int64)),
      image_grid_thw=torch.tensor(GRIDS), attention_mask=torch.tensor(mask))
  pos, delta = rope.get_rope_index(ids, GRIDS, image_token_id=IMG, attention_mask_bt=mask)
  np.testing.assert_array_equal(pos, ref_pos.numpy())
  np.testing.assert_array_equal(delta, ref_delta.numpy().reshape(-1))


@pytest.mark.parametrize("padding_side", ["left", "right"])
def test_logits(models, jit_forward, padding_side):
  hf, _, _ = models
  ids, mask, pixels = _batch(padding_side)
  ref = _torch_logits(hf, ids, mask, pixels)
  pos, _ = rope.get_rope_index(ids, GRIDS, image_token_id=IMG, attention_mask_bt=mask)
  inputs = image_inputs(GRIDS)
  ours = jit_forward(jnp.asarray(ids), jnp.asarray(mask), jnp.asarray(pixels), inputs["image_pos_hw_n2"],
                     inputs["image_segment_n"], jnp.asarray(pos))
  _assert_close(ours, ref, mask.astype(bool))  # padding positions are garbage in both


def test_text_only_logits(models):
  hf, model, _ = models
  ids = np.random.RandomState(3).randint(4, 300, (2, 7))
  mask = np.ones_like(ids)
  mask[1, :2] = 0
  with torch.no_grad():
    ref = hf(input_ids=torch.tensor(ids), attention_mask=torch.tensor(mask)).logits.numpy()
  _assert_close(model(jnp.asarray(ids), jnp.asarray(mask)), ref, mask.astype(bool))


@pytest.mark.parametrize("per_layer", [False, True])  # the cache stacked (L, B, S, m, k) or one array per layer
def test_kv_cache_prefill_then_decode_matches_full_forward(models, jit_forward, per_layer):
  _, model, cfg = models
  ids, mask, pixels = _batch("left")
  n_new = 3
  pos, _ = rope.get_rope_index(ids, GRIDS, image_token_id=IMG, attention_mask_bt=mask)
  inputs = image_inputs(GRIDS)
  full = np.asarray(jit_forward(jnp.asarray(ids), jnp.asarray(mask), jnp.asarray(pixels),
                                inputs["image_pos_hw_n2"], inputs["image_segment_n"], jnp.asarray(pos)))
  t0 = ids.shape[1] - n_new
  prompt_pos, prompt_delta = rope.get_rope_index(ids[:, :t0], GRIDS, image_token_id=IMG, attention_mask_bt=mask[:, :t0])
  cache = init_cache(cfg.text, 2, ids.shape[1] + 2, rope_delta_b=prompt_delta, per_layer=per_layer)
  logits, cache = model(jnp.asarray(ids[:, :t0]), jnp.asarray(mask[:, :t0]), jnp.asarray(pixels),
                        inputs["image_pos_hw_n2"], inputs["image_segment_n"], jnp.asarray(prompt_pos),
                        kv_cache=cache, cache_index=0)
  steps = [np.asarray(logits)]
  graphdef, state = nnx.split(model)

  @jax.jit
  def decode_step(state, tok_b1, cache, index):
    return nnx.merge(graphdef, state)(tok_b1, jnp.ones_like(tok_b1), kv_cache=cache, cache_index=index)

  for k in range(t0, ids.shape[1]):
    logits, cache = decode_step(state, jnp.asarray(ids[:, k:k + 1]), cache, jnp.int32(k))
    steps.append(np.asarray(logits))
  incremental = np.concatenate(steps, axis=1)
  _assert_close(incremental, full, mask.astype(bool))
  assert cache.per_layer == per_layer and cache.stacked().keys.shape == (cfg.text.num_layers, 2) + (
      ids.shape[1] + 2, cfg.text.num_kv_heads, cfg.text.head_dim)


def test_bf16_compute_with_fp32_params(models, tmp_path_factory):
  """bf16 compute stays close to the fp32 reference (a loose bound: bf16 has 8 mantissa bits)."""
  hf, _, _ = models
  path = str(tmp_path_factory.mktemp("bf16"))
  hf.save_pretrained(path)
  model, cfg = load_pretrained(path, dtype="bfloat16", param_dtype="float32")
  assert model.language_model.layers[0].mlp.up_proj.kernel[...].dtype == jnp.float32
  ids, mask, pixels = _batch("left")
  ref = _torch_logits(hf, ids, mask, pixels)
  pos, _ = rope.get_rope_index(ids, GRIDS, image_token_id=IMG, attention_mask_bt=mask)
  logits = nnx.jit(lambda m, *a: m(*a))(model, jnp.asarray(ids), jnp.asarray(mask), jnp.asarray(pixels),
                                       *image_inputs(GRIDS).values(), jnp.asarray(pos))
  assert logits.dtype == jnp.bfloat16
  diff = np.abs(np.asarray(logits, np.float32) - ref)[mask.astype(bool)]
  print(f"bf16 max abs diff {diff.max():.3e}, mean {diff.mean():.3e} (scale {np.abs(ref).max():.2f})")
  assert diff.max() <= 0.05 * np.abs(ref).max()


def test_attention_option_reaches_every_attention_module(models, tmp_path_factory):
  """`attention=` selects the kernel of every softmax attention (the cuDNN one itself needs an NVIDIA GPU: its
  speed and agreement are measured by `benchmarks/latency.py --attention xla,cudnn`); fp32 + cuDNN is refused."""
  hf, _, _ = models
  path = str(tmp_path_factory.mktemp("attn"))
  hf.save_pretrained(path)
  model, cfg = load_pretrained(path, dtype="bfloat16", param_dtype="bfloat16", attention="cudnn")
  assert cfg.attention == "cudnn"
  impls = {m.attention for _, m in nnx.iter_graph(model) if hasattr(m, "attention") and isinstance(m, nnx.Module)}
  assert impls == {"cudnn"}
  n_attn = sum(1 for _, m in nnx.iter_graph(model) if type(m).__name__ in ("Attention", "VisionAttention"))
  assert n_attn == cfg.text.num_layers + cfg.vision.depth
  with pytest.raises(ValueError, match="bfloat16 or float16"):
    load_pretrained(path, attention="cudnn")
  with pytest.raises(ValueError, match="expected one of"):
    load_pretrained(path, dtype="bfloat16", attention="flash")
