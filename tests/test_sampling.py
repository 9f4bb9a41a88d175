"""The jitted KV-cache sampler and the Policy, against transformers' PyTorch `generate` / forward and its logits
warpers, the regex answer parser, and a scripted decoder (tiny random models, CPU)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from flax import nnx
from transformers import Qwen2VLConfig as HFConfig
from transformers import Qwen2VLForConditionalGeneration
from transformers.generation.logits_process import (TemperatureLogitsWarper, TopKLogitsWarper,
                                                    TopPLogitsWarper)

from endovla_jax.data.prompts import PROMPT_TYPES, prompt_text
from endovla_jax.model import decode_kernels
from endovla_jax.model import processor as proc
from endovla_jax.model import sampling
from endovla_jax.model.batch import model_batch
from endovla_jax.model.config import SIBLING_PROJECTIONS, SINGLE_ROW_MATMULS, Qwen2VLConfig
from endovla_jax.model.hf_io import load_pretrained
from endovla_jax.model.layers import SEPARATE_SIBLINGS_MIN_ROWS, sibling_inputs, single_row_matmul
from endovla_jax.model.qwen2vl import graph_def
from endovla_jax.model.rope import text_position_ids
from endovla_jax.model.text import init_cache
from endovla_jax.model.tokenizer import TINY_VOCAB_SIZE, build_tiny_tokenizer, save_tiny_tokenizer
from endovla_jax.policy import Policy
from endovla_jax.rl import grammar
from endovla_jax.rl.rewards import reference_parse

NEW_TOKENS = 16
# Different lengths and image sizes per row (pixels; smart_resize keeps these multiples of 28).
IMAGE_SIZES = ((56, 56), (84, 56), (56, 112))
INSTRUCTIONS = ("Find the polyp.", prompt_text("ia", "sphere polyp"), "Where is the black circular marker now?")


def _hf_config(tok) -> HFConfig:
  vocab = tok.get_vocab()
  eos = [vocab["<|im_end|>"], vocab["<|endoftext|>"]]
  return HFConfig(
      text_config=dict(vocab_size=TINY_VOCAB_SIZE, hidden_size=128, intermediate_size=256,
                       num_hidden_layers=2, num_attention_heads=4, num_key_value_heads=2, rms_norm_eps=1e-6,
                       pad_token_id=vocab["<|endoftext|>"], eos_token_id=eos, bos_token_id=None,
                       rope_parameters=dict(rope_type="default", rope_theta=10000.0, mrope_section=[4, 6, 6])),
      vision_config=dict(depth=2, embed_dim=64, hidden_size=128, num_heads=4, mlp_ratio=4),
      image_token_id=vocab["<|image_pad|>"], video_token_id=vocab["<|video_pad|>"],
      vision_start_token_id=vocab["<|vision_start|>"], vision_end_token_id=vocab["<|vision_end|>"],
      tie_word_embeddings=False)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
  """A random tiny Qwen2-VL checkpoint dir (weights larger than the default init so outputs vary) + torch model."""
  path = str(tmp_path_factory.mktemp("sampling_ckpt"))
  tok = build_tiny_tokenizer()
  torch.manual_seed(0)
  hf = Qwen2VLForConditionalGeneration(_hf_config(tok))
  g = torch.Generator().manual_seed(0)
  with torch.no_grad():
    for name, p in hf.named_parameters():
      noise = torch.randn(p.shape, generator=g)
      p.copy_(1.0 + 0.1 * noise if "norm" in name or "ln_q" in name else 0.08 * noise)
  hf.save_pretrained(path)
  save_tiny_tokenizer(path)
  proc.ImageProcessorConfig().save(path)
  hf = Qwen2VLForConditionalGeneration.from_pretrained(path, attn_implementation="eager").eval()
  return path, hf


@pytest.fixture(scope="module")
def model(checkpoint):
  return load_pretrained(checkpoint[0])[0]


@pytest.fixture(scope="module")
def processor(checkpoint):
  return proc.Processor.from_dir(checkpoint[0])


def _image_prompts(processor):
  """Three prompts with one image each of different sizes and different text lengths, left-padded."""
  rs = np.random.RandomState(0)
  examples = [processor.encode([rs.randint(0, 256, (h, w, 3), dtype=np.uint8)], text)
              for (h, w), text in zip(IMAGE_SIZES, INSTRUCTIONS)]
  collated = processor.collate(examples, padding_side="left")
  assert len({e.length for e in examples}) == 3
  return collated


def _text_prompts(processor, texts, buckets=None):
  examples = [processor.tokenize(np.zeros((0, 3), np.int32), t) for t in texts]
  return processor.collate(examples, padding_side="left", buckets=buckets)


def _torch_inputs(collated, image_token_id):
  ids = torch.tensor(collated["input_ids"], dtype=torch.long)
  out = dict(input_ids=ids, attention_mask=torch.tensor(collated["attention_mask"], dtype=torch.long),
             mm_token_type_ids=(ids == image_token_id).long())
  if "pixel_values" in collated:
    out.update(pixel_values=torch.tensor(collated["pixel_values"]),
               image_grid_thw=torch.tensor(collated["image_grid_thw"], dtype=torch.long))
  return out


@pytest.mark.parametrize("siblings", ["xla", "separate"])  # "auto" is one of the two by shape (test below)
def test_greedy_matches_transformers_generate(checkpoint, model, processor, siblings):
  """A batch of prompts of different lengths and image sizes; with `sibling_projections="separate"` q/k/v and
  gate/up of the prefill and of the batched decode steps read their input through an optimization barrier."""
  _, hf = checkpoint
  cfg = model.cfg.replace(sibling_projections=siblings)
  collated = _image_prompts(processor)
  out = sampling.generate((graph_def(cfg), nnx.state(model)), model_batch(collated, cfg), jax.random.key(0),
                          sampling.SamplingConfig(max_new_tokens=NEW_TOKENS, temperature=0.0))
  with torch.no_grad():
    ref = hf.generate(**_torch_inputs(collated, cfg.image_token_id), max_new_tokens=NEW_TOKENS, do_sample=False,
                      eos_token_id=list(cfg.eos_token_ids), pad_token_id=cfg.pad_token_id)
  ref = ref[:, collated["input_ids"].shape[1]:].numpy()
  ours = np.asarray(out.tokens_bn)
  print("ours\n", ours, "\ntransformers\n", ref)
  assert ref.shape[1] <= NEW_TOKENS
  np.testing.assert_array_equal(ours[:, :ref.shape[1]], ref)
  assert (ours[:, ref.shape[1]:] == cfg.pad_token_id).all()  # transformers stops once every row is done
  assert len(np.unique(ours)) > 5  # the random model is not degenerate


@pytest.mark.parametrize("form,kernels", [(f, "xla") for f in SINGLE_ROW_MATMULS]
                         + [("rows2", "pallas"), ("rows2", "pallas_attention"), ("rows2", "pallas_attention+xlamlp")])
def test_batch_one_greedy_matches_transformers_for_each_decode_step_form(checkpoint, model, processor, form, kernels,
                                                                         monkeypatch):
  """At batch 1 every decode-step projection takes `single_row_matmul` (layers.single_row_matmul), or the whole
  step runs as the fused Pallas kernels (`decode_kernels="pallas"` or `"pallas_attention"`, interpreted here).
  "pallas_attention" takes the Sampler's (N, K) copies of the MLP weights through `decode_kernels.gemv_nk` by
  default (counted, so a step that kept XLA's MLP fails); "+xlamlp" keeps XLA's MLP and makes no copies."""
  from endovla_jax.model import decode_kernels
  _, hf = checkpoint
  kernels, *switches = kernels.split("+")
  cfg = model.cfg.replace(single_row_matmul=form, decode_kernels=kernels)
  rs = np.random.RandomState(1)
  collated = processor.collate([processor.encode([rs.randint(0, 256, (56, 84, 3), dtype=np.uint8)],
                                                 INSTRUCTIONS[1])], padding_side="left")
  traced = []
  gemv_nk = decode_kernels.gemv_nk
  monkeypatch.setattr(decode_kernels, "gemv_nk", lambda x, ws, **kw: traced.append(len(ws)) or gemv_nk(x, ws, **kw))
  with decode_kernels.switched(*switches):
    out = sampling.generate((graph_def(cfg), nnx.state(model)), model_batch(collated, cfg), jax.random.key(0),
                            sampling.SamplingConfig(max_new_tokens=NEW_TOKENS, temperature=0.0))
  # gate/up + SwiGLU, then down, a layer
  assert traced == ([2, 1] * cfg.text.num_layers if kernels == "pallas_attention" and not switches else [])
  with torch.no_grad():
    ref = hf.generate(**_torch_inputs(collated, cfg.image_token_id), max_new_tokens=NEW_TOKENS, do_sample=False,
                      eos_token_id=list(cfg.eos_token_ids), pad_token_id=cfg.pad_token_id)
  ref = ref[:, collated["input_ids"].shape[1]:].numpy()
  np.testing.assert_array_equal(np.asarray(out.tokens_bn)[:, :ref.shape[1]], ref)


def test_mlp_copies_are_made_where_batch_ones_fused_step_reads_them(model, monkeypatch):
  """`Sampler(mlp_copies="auto")` keeps (N, K) copies of the decoder MLPs' kernels (the kernels transposed, after
  the other weights) only for a model whose one-row step is "pallas_attention" with no active LoRA adapter and
  decode_kernels.NK_MLP on; "none" / "transposed" say so; a sharding plan takes none."""
  from endovla_jax.model import decode_kernels
  from endovla_jax.model.lora import LoRAConfig, apply_lora
  config = sampling.SamplingConfig(max_new_tokens=2, temperature=0.0)
  fused = (graph_def(model.cfg.replace(decode_kernels="pallas_attention")), nnx.state(model))
  sampler = sampling.Sampler(fused, config)
  assert sampler.mlp_copies == "transposed"
  layers = model.language_model.layers
  copies = sampler._bound[1][-3 * len(layers):]
  kernels = [lin.kernel[...] for layer in layers for lin in (layer.mlp.gate_proj, layer.mlp.up_proj,
                                                             layer.mlp.down_proj)]
  for copy, kernel in zip(copies, kernels, strict=True):
    np.testing.assert_array_equal(np.asarray(copy), np.asarray(kernel).T)
  assert sampling.Sampler(fused, config, mlp_copies="none").mlp_copies == "none"
  assert sampling.Sampler(model, config).mlp_copies == "none"  # the tiny model's step is XLA's here (CPU, f32)
  assert sampling.Sampler(model, config, mlp_copies="transposed").mlp_copies == "transposed"
  with decode_kernels.switched("xlamlp"):
    assert sampling.Sampler(fused, config).mlp_copies == "none"
  adapted = nnx.merge(*fused)
  apply_lora(adapted, LoRAConfig(rank=2, alpha=4.0), rngs=nnx.Rngs(0))
  assert sampling.Sampler(adapted, config).mlp_copies == "none"
  with pytest.raises(ValueError, match="mlp_copies='both'"):
    sampling.Sampler(fused, config, mlp_copies="both")


def test_pack_leaves_round_trip():
  rng = np.random.default_rng(0)
  leaves = [jnp.asarray(rng.standard_normal(shape), dtype) for shape, dtype in
            [((3, 4), jnp.float32), ((4,), jnp.float32), ((3, 4), jnp.float32), ((3, 4), jnp.bfloat16),
             ((2, 2), jnp.float32), ((3, 4), jnp.float32), ((4,), jnp.float32)]]
  stacks, packing = sampling.pack_leaves(leaves)
  # One array per distinct (shape, dtype): (3, 4) f32 x3, (4,) f32 x2, and the two singletons as they were.
  assert sorted(tuple(x.shape) for x in stacks) == [(2, 2), (2, 4), (3, 3, 4), (3, 4)]
  vec_stacks, vec_packing = sampling.pack_leaves(leaves, max_ndim=1)  # only the two (4,) f32 stacked
  assert sorted(tuple(x.shape) for x in vec_stacks) == [(2, 2), (2, 4), (3, 4), (3, 4), (3, 4), (3, 4)]
  for stacks, packing in ((stacks, packing), (vec_stacks, vec_packing)):
    back = jax.jit(sampling.unpack_leaves, static_argnums=1)(stacks, packing)
    for a, b in zip(leaves, back):
      assert a.dtype == b.dtype and a.shape == b.shape
      np.testing.assert_array_equal(np.asarray(a, np.float32), np.asarray(b, np.float32))


def test_packed_weights_sample_the_same(model, processor):
  """`Sampler(pack_weights="all")` and the default ("auto": "vectors" on one device) pass the weights as fewer
  stacks: same tokens and log-probs as unpacked, new `state=` still taken (unpacked)."""
  config = sampling.SamplingConfig(max_new_tokens=6, temperature=1.0, exit_check_interval=0)
  batch = model_batch(_image_prompts(processor), model.cfg)
  plain, packed, default = (sampling.Sampler(model, config, vision_call="joint", **kw)  # one call: all weights
                            for kw in (dict(pack_weights="none"), dict(pack_weights="all"), {}))
  n_leaves = len(jax.tree.leaves(nnx.state(model)))
  assert len(plain._bound[1]) == n_leaves and plain.pack_weights == "none"
  assert len(packed._bound[1]) < n_leaves // 2  # the tiny model has 2 layers a tower: 58 arrays -> 16
  n_vectors = sum(x.ndim <= 1 for x in jax.tree.leaves(nnx.state(model)))
  assert default.pack_weights == "vectors" and len(default._bound[1]) < n_leaves - n_vectors // 2
  want = jax.device_get(plain(batch, jax.random.key(3)))
  for other in (packed, default):
    got = jax.device_get(other(batch, jax.random.key(3)))
    for a, b in zip(want, got):
      np.testing.assert_array_equal(a, b)
  state = jax.tree.map(lambda x: x * 0.5 if jnp.issubdtype(x.dtype, jnp.floating) else x, nnx.state(model))
  want, got = plain(batch, jax.random.key(3), state=state), packed(batch, jax.random.key(3), state=state)
  np.testing.assert_array_equal(np.asarray(want.logprobs_bn), np.asarray(got.logprobs_bn))
  assert not np.array_equal(np.asarray(want.logprobs_bn), np.asarray(plain(batch, jax.random.key(3)).logprobs_bn))
  with pytest.raises(ValueError, match="pack_weights='some'"):
    sampling.Sampler(model, config, pack_weights="some")


def test_vision_call_ahead_samples_the_same(model, processor):
  """`Sampler(vision_call="ahead")` runs the vision tower as a call of its own with the tower's weights only (the
  decoder's call gets the rest): same tokens and log-probs as the one call, for images of different sizes
  (packed), of one size (stacked), and text alone; `state=` still runs the one call."""
  config = sampling.SamplingConfig(max_new_tokens=5, temperature=1.0, exit_check_interval=0)
  rs = np.random.RandomState(2)
  same_size = processor.collate([processor.encode([rs.randint(0, 256, (56, 84, 3), dtype=np.uint8)], text)
                                 for text in INSTRUCTIONS[:2]], padding_side="left")
  batches = [model_batch(c, model.cfg) for c in (_image_prompts(processor), same_size)]
  batches.append(model_batch(_text_prompts(processor, INSTRUCTIONS[:2]), model.cfg))
  assert batches[0]["pixel_values_np"].ndim == 2 and batches[1]["pixel_values_np"].ndim == 3  # packed, stacked
  n_vision = len(jax.tree.leaves(nnx.state(model.visual)))
  n_leaves = len(jax.tree.leaves(nnx.state(model)))
  for pack in ("none", "vectors"):
    joint = sampling.Sampler(model, config, pack_weights=pack, vision_call="joint")
    ahead = (sampling.Sampler(model, config, pack_weights=pack, vision_call="ahead") if pack == "none"
             else sampling.Sampler(model, config))  # the default: "auto" = "vectors" and "ahead" on one device
    assert ahead.vision_call == "ahead" and ahead.pack_weights == pack
    if pack == "none":  # each call gets its own part of the weights
      assert len(ahead._vision[1]) == n_vision and len(ahead._bound[1]) == n_leaves - n_vision
    for batch in batches:
      want, got = jax.device_get(joint(batch, jax.random.key(5))), jax.device_get(ahead(batch, jax.random.key(5)))
      np.testing.assert_array_equal(got.tokens_bn, want.tokens_bn)
      np.testing.assert_allclose(got.logprobs_bn, want.logprobs_bn, atol=1e-6)
  state = jax.tree.map(lambda x: x * 0.5 if jnp.issubdtype(x.dtype, jnp.floating) else x, nnx.state(model))
  np.testing.assert_array_equal(np.asarray(ahead(batches[0], jax.random.key(5), state=state).logprobs_bn),
                                np.asarray(joint(batches[0], jax.random.key(5), state=state).logprobs_bn))
  with decode_kernels.switched("vitpallas"):  # a trace-time switch the tower reads: a tower function of its own
    switched = sampling.Sampler(model, config)
  assert switched._vision[0] is not ahead._vision[0] and sampling.Sampler(model, config)._vision[0] is ahead._vision[0]
  with decode_kernels.switched("nocopies"):  # batches placed whole every call (sharding.put_batch), same samples
    uncached = sampling.Sampler(model, config)
  assert ahead._copies is not None and uncached._copies is None
  np.testing.assert_array_equal(np.asarray(uncached(batches[1], jax.random.key(5)).tokens_bn),
                                np.asarray(ahead(batches[1], jax.random.key(5)).tokens_bn))
  with pytest.raises(ValueError, match="vision_call='later'"):
    sampling.Sampler(model, config, vision_call="later")


def test_xla_options_reach_the_samplers_compiles(model, processor, monkeypatch):
  """`sampling.XLA_OPTIONS` are the compiler options of the Sampler's programs, `VISION_XLA_OPTIONS` (switch
  "gemmv2" sets one) of the tower's own call too: a Sampler made under the switch gets functions of its own, and
  an option XLA does not know fails its first call with the option's name. Switch "ropefence" (which gemmv2all
  needs) samples the same."""
  config = sampling.SamplingConfig(max_new_tokens=2, exit_check_interval=0)
  plain = sampling.Sampler(model, config)
  assert sampling.compiler_options() is None
  with decode_kernels.switched("gemmv2"):
    assert sampling.compiler_options(vision=True) == {"xla_gpu_experimental_gemm_fusion_v2": True}
    assert sampling.compiler_options() is None  # the decoder's call: v2 does not compile M-RoPE's slices
    lt = sampling.Sampler(model, config)
  assert sampling.compiler_options(vision=True) is None
  assert lt._vision[0] is not plain._vision[0] and lt._bound[0] is not plain._bound[0]
  batch = model_batch(_image_prompts(processor), model.cfg)
  with decode_kernels.switched("ropefence"):  # the decoder's rotary tables behind a barrier (for gemmv2all)
    fenced = sampling.Sampler(model, config)
  want, got = jax.device_get(plain(batch, jax.random.key(1))), jax.device_get(fenced(batch, jax.random.key(1)))
  np.testing.assert_array_equal(got.tokens_bn, want.tokens_bn)
  np.testing.assert_allclose(got.logprobs_bn, want.logprobs_bn, atol=1e-6)
  monkeypatch.setattr(sampling, "XLA_OPTIONS", (("xla_no_such_option_here", True),))
  with pytest.raises(Exception, match="xla_no_such_option_here"):
    sampling.Sampler(model, config)(batch, jax.random.key(0))


def test_lower_gives_the_calls_of_real_and_abstract_weights(model, processor):
  """`Sampler.lower` lowers the calls one sampler call makes (the tower's, then prefill + decode) without running
  them, from real weights or abstract ones (shapes only, as `benchmarks/deviceless_hlo.py` lowers the 2B): the
  same programs, the tower's output as the decoder call's input."""
  config = sampling.SamplingConfig(max_new_tokens=3, exit_check_interval=0)
  batch = model_batch(_image_prompts(processor), model.cfg)
  graphdef, state = nnx.split(model)
  shapes = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state)
  real = sampling.Sampler(model, config).lower(batch, jax.random.key(0))
  abstract = sampling.Sampler((graphdef, shapes), config).lower(batch, jax.random.key(0))
  assert set(real) == set(abstract) == {"vision", "generate"}
  n_tokens = int(np.sum(batch["input_ids_bt"] == model.cfg.image_token_id))
  assert real["vision"].out_info.shape == (n_tokens, model.cfg.text.hidden_size)
  assert real["generate"].out_info.tokens_bn.shape == (batch["input_ids_bt"].shape[0], 3)
  for call in real:
    assert real[call].as_text() == abstract[call].as_text()


def test_per_layer_cache_samples_the_same(model, processor):
  """The default `SamplingConfig(cache_layout="per_layer")` carries the KV cache as one array per layer through
  prefill and decode loop: the same tokens and log-probs as the stacked cache, for images of different sizes and
  text alone."""
  batches = [model_batch(_image_prompts(processor), model.cfg),
             model_batch(_text_prompts(processor, INSTRUCTIONS[:2]), model.cfg)]
  config = sampling.SamplingConfig(max_new_tokens=6, temperature=1.0, exit_check_interval=0)
  assert config.cache_layout == "per_layer"
  per_layer = sampling.Sampler(model, config)
  stacked = sampling.Sampler(model, dataclasses.replace(config, cache_layout="stacked"))
  for batch in batches:
    want = jax.device_get(stacked(batch, jax.random.key(4)))
    got = jax.device_get(per_layer(batch, jax.random.key(4)))
    np.testing.assert_array_equal(got.tokens_bn, want.tokens_bn)
    np.testing.assert_allclose(got.logprobs_bn, want.logprobs_bn, atol=1e-6)
  assert len(np.unique(want.tokens_bn)) > 2
  with pytest.raises(ValueError, match="cache_layout"):
    sampling.SamplingConfig(cache_layout="ragged")
  with pytest.raises(ValueError, match="stacked cache"):  # the fused batch-1 step updates the stack in place
    pallas = nnx.merge(graph_def(model.cfg.replace(decode_kernels="pallas")), nnx.state(model))
    cache = init_cache(model.cfg.text, 1, 8, per_layer=True)
    pallas.language_model(jnp.zeros((1, 1, model.cfg.text.hidden_size)), jnp.zeros((3, 1, 1), jnp.int32),
                          jnp.ones((1, 1)), cache, 2)


@pytest.mark.parametrize("cache_layout,switches", [("per_layer", ()), ("stacked", ()),
                                                    ("per_layer", ("rowswrite", "rowscombine")),
                                                    ("stacked", ("rowswrite",))])
def test_batched_decode_attention_kernel_samples_the_same(model, processor, monkeypatch, cache_layout, switches):
  """`Qwen2VLConfig(batched_decode_attention="pallas")`: every decode step attends with `decode_kernels.attend_rows`
  (one call a layer, the cache padded to whole chunks by the sampler) and samples the tokens and log-probs of XLA's
  attention, for a batch of images of different sizes, with either cache layout; so does `attend_rows_update`
  writing the new token's k / v into the cache itself (no XLA update) and combining its slot splits in the kernel
  (`decode_kernels.ROWS_WRITE_CACHE` / `ROWS_COMBINE`, here 2+ splits a row)."""
  traced = []
  for name in ("attend_rows", "attend_rows_update"):
    monkeypatch.setattr(decode_kernels, name, lambda *a, _f=getattr(decode_kernels, name), _n=name, **kw:
                        traced.append((_n, a[1].shape, kw.get("new") is not None, kw.get("counts") is not None))
                        or _f(*a, **kw))
  batch = model_batch(_image_prompts(processor), model.cfg)
  config = sampling.SamplingConfig(max_new_tokens=5, temperature=1.0, exit_check_interval=0,
                                   cache_layout=cache_layout)
  kernel_model = nnx.merge(graph_def(model.cfg.replace(batched_decode_attention="pallas")), nnx.state(model))
  want = jax.device_get(sampling.Sampler(model, config)(batch, jax.random.key(6)))
  assert not traced
  with decode_kernels.switched(*switches, "attend1024"):
    got = jax.device_get(sampling.Sampler(kernel_model, config)(batch, jax.random.key(6)))
  layers, rows = model.cfg.text.num_layers, batch["input_ids_bt"].shape[0]
  assert len(traced) == layers and all(shape[-3] % decode_kernels.ATTEND_CHUNK == 0 for _, shape, *_ in traced)
  assert traced[0][1][:-3] == ((rows,) if cache_layout == "per_layer" else (layers, rows))
  writes, combines = "rowswrite" in switches, "rowscombine" in switches
  assert {t[0] for t in traced} == {"attend_rows_update" if switches else "attend_rows"}
  assert all(t[2:] == (writes, combines) for t in traced if t[0] == "attend_rows_update")
  if combines:
    with decode_kernels.switched("attend1024"):
      chunks = traced[0][1][-3] // decode_kernels.ATTEND_CHUNK
      assert decode_kernels.attend_splits(rows * model.cfg.text.num_kv_heads, chunks) > 1
  np.testing.assert_array_equal(got.tokens_bn, want.tokens_bn)
  np.testing.assert_allclose(got.logprobs_bn, want.logprobs_bn, atol=1e-5)
  assert len(np.unique(want.tokens_bn)) > 2


def test_single_row_matmul_forms_agree():
  rng = np.random.default_rng(0)
  w = jnp.asarray(rng.standard_normal((48, 24)), jnp.float32)
  for shape in ((48,), (1, 48), (1, 1, 48)):
    x = jnp.asarray(rng.standard_normal(shape), jnp.float32)
    for form in SINGLE_ROW_MATMULS:
      y = jax.jit(single_row_matmul, static_argnums=2)(x, w, form)
      assert y.shape == shape[:-1] + (24,)
      np.testing.assert_allclose(np.asarray(y), np.asarray(x) @ np.asarray(w), rtol=1e-5, atol=1e-5)
  with pytest.raises(ValueError, match="single_row_matmul='rows3'"):
    Qwen2VLConfig(single_row_matmul="rows3")
  with pytest.raises(ValueError, match="sibling_projections='merged'"):
    Qwen2VLConfig(sibling_projections="merged")


def test_separate_sibling_inputs_give_the_same_values_and_gradients():
  """`sibling_inputs(..., "separate")` (an optimization barrier, which XLA GPU's dot merger cannot see through) is
  the identity in values and in gradients (training runs through it too); a one-row input passes straight."""
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.standard_normal((2, 3, 8)), jnp.float32)
  wg, wu = (jnp.asarray(rng.standard_normal((8, 5)), jnp.float32) for _ in range(2))

  def swiglu(x, form):
    xg, xu = sibling_inputs(x, 2, form)
    return jnp.sum(jax.nn.silu(xg @ wg) * (xu @ wu))

  want = np.asarray(x) @ np.asarray(wg)
  want = np.sum(want / (1 + np.exp(-want)) * (np.asarray(x) @ np.asarray(wu)))
  for form in SIBLING_PROJECTIONS:
    value, grad = jax.jit(jax.value_and_grad(swiglu), static_argnums=1)(x, form)
    np.testing.assert_allclose(float(value), want, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(grad), np.asarray(jax.grad(swiglu)(x, "xla")), rtol=1e-5, atol=1e-5)
  assert "optimization_barrier" in jax.jit(swiglu, static_argnums=1).lower(x, "separate").as_text()
  assert "optimization_barrier" not in jax.jit(swiglu, static_argnums=1).lower(x[:1, :1], "separate").as_text()
  # "auto": merged below SEPARATE_SIBLINGS_MIN_ROWS rows (batched decode), apart from there on (prefill).
  for rows, barrier in ((SEPARATE_SIBLINGS_MIN_ROWS - 1, False), (SEPARATE_SIBLINGS_MIN_ROWS, True)):
    x_rows = jnp.ones((1, rows, 8), jnp.float32)
    assert ("optimization_barrier" in jax.jit(swiglu, static_argnums=1).lower(x_rows, "auto").as_text()) == barrier
  with pytest.raises(ValueError, match="'apart'"):
    sibling_inputs(x, 2, "apart")


def _reference_logits(hf, collated, tokens_bn, mask_bn, image_token_id):
  """transformers' full forward over prompt + completion -> logits predicting each completion token."""
  full = dict(collated)
  full["input_ids"] = np.concatenate([collated["input_ids"], tokens_bn], axis=1)
  full["attention_mask"] = np.concatenate([collated["attention_mask"], mask_bn], axis=1)
  t = collated["input_ids"].shape[1]
  with torch.no_grad():
    logits = hf(**_torch_inputs(full, image_token_id)).logits
  return logits[:, t - 1:-1].double()


def test_logprobs_match_full_forward(checkpoint, model, processor):
  _, hf = checkpoint
  cfg = model.cfg
  collated = _image_prompts(processor)
  config = sampling.SamplingConfig(max_new_tokens=NEW_TOKENS, temperature=0.7, top_k=40, top_p=0.9,
                                   exit_check_interval=4)  # 15 steps in chunks of 4: a masked tail step
  out = jax.device_get(sampling.generate(model, model_batch(collated, cfg), jax.random.key(3), config))
  logits = _reference_logits(hf, collated, out.tokens_bn, out.mask_bn, cfg.image_token_id)
  tokens = torch.tensor(out.tokens_bn, dtype=torch.long)
  mask = out.mask_bn.astype(bool)
  assert mask.sum() > 2 * NEW_TOKENS
  raw = torch.log_softmax(logits, -1).gather(-1, tokens[..., None])[..., 0].numpy()
  np.testing.assert_allclose(out.logprobs_bn[mask], raw[mask], atol=1e-4)
  # The sampling distribution: transformers' warpers (temperature, top-k, top-p) on the same logits.
  b, n, v = logits.shape
  flat = logits.reshape(b * n, v).float()
  for warper in (TemperatureLogitsWarper(0.7), TopKLogitsWarper(40), TopPLogitsWarper(0.9)):
    flat = warper(None, flat)
  warped = torch.log_softmax(flat.double(), -1).reshape(b, n, v).gather(-1, tokens[..., None])[..., 0].numpy()
  np.testing.assert_allclose(out.sample_logprobs_bn[mask], warped[mask], atol=1e-4)
  assert (out.logprobs_bn[~mask] == 0).all() and (out.tokens_bn[~mask] == cfg.pad_token_id).all()


def test_unpadded_prefill_matches_the_masked_form(model, processor):
  """A batch without padding (its host mask all ones) prefills with causal-only attention among its own tokens;
  the same batch with the mask already on the device (not inspected) takes the masked form over the cache's
  slots. Both are compiled (two programs) and sample the same tokens with the same log-probs."""
  rs = np.random.RandomState(2)
  image = rs.randint(0, 256, (56, 84, 3), dtype=np.uint8)
  collated = processor.collate([processor.encode([image], INSTRUCTIONS[0])] * 2, padding_side="left")
  batch = model_batch(collated, model.cfg)
  assert sampling.is_unpadded(batch)
  sampler = sampling.Sampler(model, sampling.SamplingConfig(max_new_tokens=NEW_TOKENS, temperature=1.0))
  before = sampler.jitted._cache_size()
  fast = jax.device_get(sampler(batch, jax.random.key(5)))
  masked_batch = dict(batch, attention_mask_bt=jnp.asarray(batch["attention_mask_bt"]))
  assert not sampling.is_unpadded(masked_batch)
  masked = jax.device_get(sampler(masked_batch, jax.random.key(5)))
  assert sampler.jitted._cache_size() == before + 2
  np.testing.assert_array_equal(fast.tokens_bn, masked.tokens_bn)
  np.testing.assert_allclose(fast.logprobs_bn, masked.logprobs_bn, atol=1e-5)
  assert len(np.unique(fast.tokens_bn)) > 3
  with pytest.raises(ValueError, match="needs an empty cache"):
    m = model.language_model
    cache = init_cache(model.cfg.text, 1, 8)
    m(jnp.zeros((1, 1, model.cfg.text.hidden_size)), jnp.zeros((3, 1, 1), jnp.int32), jnp.ones((1, 1)), cache, 2,
      unpadded=True)


def test_last_only_decoder_call_equals_the_full_call_at_the_last_token(model):
  """`last_only` (the sampler's prefill): the last layer runs the last token alone after writing every token's
  keys / values, so its (B, 1, D) hidden state and the cache equal the full call's, left-padded or unpadded, with a
  cache or without."""
  text = model.language_model
  b, t, d = 2, 7, model.cfg.text.hidden_size
  x = jax.random.normal(jax.random.key(3), (b, t, d), jnp.float32)
  padded = jnp.asarray([[0, 0, 1, 1, 1, 1, 1], [1] * t], jnp.int32)
  for mask, unpadded in ((padded, False), (jnp.ones((b, t), jnp.int32), True), (jnp.ones((b, t), jnp.int32), False)):
    pos = text_position_ids(mask)
    for with_cache in (True, False):
      cache = init_cache(model.cfg.text, b, t + 3) if with_cache else None
      call = lambda last_only: text(x, pos, mask, cache, 0 if with_cache else None,  # noqa: E731
                                    unpadded=unpadded, last_only=last_only)
      (full, full_cache), (last, last_cache) = call(False), call(True)
      assert full.shape == (b, t, d) and last.shape == (b, 1, d)
      np.testing.assert_allclose(np.asarray(last[:, 0]), np.asarray(full[:, -1]), atol=2e-5, rtol=2e-5)
      if with_cache:
        for a, c in zip(jax.tree.leaves(full_cache), jax.tree.leaves(last_cache)):
          np.testing.assert_array_equal(np.asarray(a), np.asarray(c))


def test_alphabet_constraint_matches_the_vocabulary_constraint_and_the_full_forward(checkpoint, model, processor,
                                                                                     monkeypatch):
  """Grammar-constrained decoding over the grammar's alphabet (logits of those tokens only in the loop, the model's
  log-probs after it, 6 hidden states a block: blocks of 2 steps, those past every row's end skipped) picks the
  greedy tokens of the vocabulary-wide constraint with the same log-probs; sampled at temperature 1 its log-probs
  are transformers' log-softmax at the tokens, and its sampling log-probs that over the tokens the grammar allows
  there (the automaton followed in numpy)."""
  _, hf = checkpoint
  cfg = model.cfg
  monkeypatch.setattr(sampling, "LOGPROB_ROWS", 6)  # blocks of 2 steps of the 3 rows
  answer_grammar = grammar.build_grammar(processor.tokenizer, vocab_size=cfg.text.vocab_size,
                                         stop_ids=cfg.eos_token_ids)
  table_sv, vocab_a = np.asarray(answer_grammar.table_sv), np.asarray(answer_grammar.vocab_a)
  assert list(vocab_a) == sorted(set(np.flatnonzero((table_sv != grammar.DEAD).any(0))) | set(cfg.eos_token_ids))
  assert len(vocab_a) < cfg.text.vocab_size // 4
  collated = _image_prompts(processor)
  batch = model_batch(collated, cfg)
  types = list(PROMPT_TYPES)
  greedy = sampling.SamplingConfig(max_new_tokens=NEW_TOKENS, temperature=0.0)
  outs = [jax.device_get(sampling.generate(model, batch, jax.random.key(0), greedy,
                                           constraint=sampling.grammar_constraint(answer_grammar, types,
                                                                                  over_alphabet=alphabet)))
          for alphabet in (True, False)]
  np.testing.assert_array_equal(outs[0].tokens_bn, outs[1].tokens_bn)
  np.testing.assert_array_equal(outs[0].mask_bn, outs[1].mask_bn)
  np.testing.assert_allclose(outs[0].logprobs_bn, outs[1].logprobs_bn, atol=1e-5)
  np.testing.assert_allclose(outs[0].sample_logprobs_bn, outs[1].sample_logprobs_bn, atol=1e-5)

  config = sampling.SamplingConfig(max_new_tokens=40, temperature=1.0, exit_check_interval=5)  # I_b's longest
  out = jax.device_get(sampling.generate(model, batch, jax.random.key(5), config,
                                         constraint=sampling.grammar_constraint(answer_grammar, types)))
  mask = out.mask_bn.astype(bool)
  assert out.finished_b.all() and mask.sum() > 3 * 3
  logits = _reference_logits(hf, collated, out.tokens_bn, out.mask_bn, cfg.image_token_id).numpy()
  logsm = logits - np.log(np.exp(logits - logits.max(-1, keepdims=True)).sum(-1, keepdims=True)) \
      - logits.max(-1, keepdims=True)
  rows, steps = np.nonzero(mask)
  np.testing.assert_allclose(out.logprobs_bn[mask], logsm[rows, steps, out.tokens_bn[mask]], atol=1e-4)
  start = np.asarray(answer_grammar.start_p)
  for r in range(mask.shape[0]):
    state = start[PROMPT_TYPES.index(types[r])]
    for i in range(mask[r].sum()):
      allowed = table_sv[state] != grammar.DEAD
      masked = np.where(allowed, logits[r, i], -np.inf)
      ref = masked[out.tokens_bn[r, i]] - masked.max() - np.log(np.exp(masked - masked.max()).sum())
      np.testing.assert_allclose(out.sample_logprobs_bn[r, i], ref, atol=1e-4)
      state = table_sv[state, out.tokens_bn[r, i]]
  assert (out.logprobs_bn[~mask] == 0).all() and (out.tokens_bn[~mask] == cfg.pad_token_id).all()


@pytest.mark.parametrize("config", [sampling.SamplingConfig(temperature=1.3, top_k=7),
                                    sampling.SamplingConfig(temperature=0.5, top_p=0.8),
                                    sampling.SamplingConfig(top_k=3, top_p=0.5)])
def test_process_logits_matches_transformers_warpers(config):
  logits = np.random.RandomState(0).randn(16, 300).astype(np.float32) * 3
  logits[:, :4] = logits[:, :1]  # ties at the top
  ref = torch.tensor(logits)
  for warper in (TemperatureLogitsWarper(config.temperature),
                 *([TopKLogitsWarper(config.top_k)] if config.top_k else []),
                 *([TopPLogitsWarper(config.top_p)] if config.top_p < 1 else [])):
    ref = warper(None, ref)
  ours = np.asarray(sampling.process_logits(jnp.asarray(logits), config))
  np.testing.assert_array_equal(np.isinf(ours), np.isinf(ref.numpy()))
  np.testing.assert_allclose(ours[~np.isinf(ours)], ref.numpy()[~np.isinf(ours)], rtol=1e-6)


def test_constrained_outputs_always_parse(model, processor):
  """1000 temperature-1 samples per answer format from the random model, every one parses."""
  cfg = model.cfg
  answer_grammar = grammar.build_grammar(processor.tokenizer, vocab_size=cfg.text.vocab_size,
                                         stop_ids=cfg.eos_token_ids)
  rows = 500
  batch = model_batch(_text_prompts(processor, ["Answer.", "Give the answer now."] * (rows // 2)), cfg)
  sampler = sampling.Sampler(model, sampling.SamplingConfig(max_new_tokens=40, temperature=1.0,
                                                            exit_check_interval=4))
  for p, prompt_type in enumerate(PROMPT_TYPES):
    n_valid, texts = 0, set()
    for rep in range(1000 // rows):
      constraint = sampling.grammar_constraint(answer_grammar, [prompt_type] * rows)
      out = jax.device_get(sampler(batch, jax.random.key(10 * p + rep), constraint=constraint))
      assert out.finished_b.all()
      for r in range(rows):
        ids = out.tokens_bn[r, :out.mask_bn[r].sum()]
        assert ids[-1] in cfg.eos_token_ids
        text = processor.decode(ids[:-1])
        texts.add(text)
        n_valid += reference_parse(text, prompt_type).valid
    print(prompt_type, n_valid, sorted(texts)[:5])
    assert n_valid == 1000
    # Sampling at temperature 1 explores the format (ia has only 18 strings: 9 actions x 2 separators).
    assert len(texts) > {"ia": 9, "ib": 500, "id": 30}[prompt_type]
  assert sampler.jitted._cache_size() == 1  # one compile for all formats and repetitions


def test_one_trace_per_shape_bucket(model, processor):
  cfg = model.cfg
  config = sampling.SamplingConfig(max_new_tokens=4, temperature=1.0)
  fn = sampling.Sampler(model, config).jitted
  before = fn._cache_size()
  buckets = (80, 160)
  for i, texts in enumerate((["Left.", "A longer prompt here."], ["Other words.", "x"], ["Right now, go.", "y z"])):
    batch = model_batch(_text_prompts(processor, texts, buckets=buckets), cfg)
    assert batch["input_ids_bt"].shape[1] == 80
    jax.block_until_ready(sampling.Sampler(model, config)(batch, jax.random.key(i)))
  assert fn._cache_size() == before + 1
  batch = model_batch(_text_prompts(processor, ["word " * 30, "short"], buckets=buckets), cfg)
  assert batch["input_ids_bt"].shape[1] == 160
  sampling.Sampler(model, config)(batch, jax.random.key(0))
  assert fn._cache_size() == before + 2


def _scripted_step(script_bnv):
  """A fake decoder: logits of step i are script[:, i]; the cache counts calls."""
  def step_fn(cache, tokens_b, i):
    return script_bnv[:, i], cache + 1
  return step_fn


@pytest.mark.parametrize("interval", [1, 4, 0])  # 0: fixed trip count, no early exit
def test_eos_stops_each_row(interval):
  eos, pad, v, n = 7, 0, 10, 6
  # Row r emits token 1 + r until step r + 1 emits EOS; the last row never does.
  stop_at = [1, 3, 99]
  script = np.full((3, 1 + sampling.decode_steps(sampling.SamplingConfig(n, exit_check_interval=interval)), v),
                   -10.0, np.float32)
  for r, s in enumerate(stop_at):
    script[r, :, 1 + r] = 10.0
    if s < script.shape[1]:
      script[r, s, eos] = 20.0
  script = jnp.asarray(script)
  run = jax.jit(lambda key: sampling.decode(_scripted_step(script), script[:, 0], jnp.zeros(()), key,
                                            sampling.SamplingConfig(max_new_tokens=n, temperature=0.0,
                                                                    exit_check_interval=interval),
                                            eos_ids=(eos, 8), pad_id=pad))
  out = jax.device_get(run(jax.random.key(0)))
  np.testing.assert_array_equal(out.tokens_bn, [[1, eos, pad, pad, pad, pad], [2, 2, 2, eos, pad, pad],
                                                [3, 3, 3, 3, 3, 3]])
  np.testing.assert_array_equal(out.mask_bn, [[1, 1, 0, 0, 0, 0], [1, 1, 1, 1, 0, 0], [1] * 6])
  np.testing.assert_array_equal(out.finished_b, [True, True, False])
  np.testing.assert_allclose(out.logprobs_bn[0, 2:], 0.0)
  # min_new_tokens bans EOS until then (transformers' MinNewTokensLengthLogitsProcessor).
  banned = jax.device_get(sampling.decode(_scripted_step(script), script[:, 0], jnp.zeros(()), jax.random.key(0),
                                          sampling.SamplingConfig(max_new_tokens=n, min_new_tokens=n,
                                                                  temperature=0.0),
                                          eos_ids=(eos, 8), pad_id=pad))
  np.testing.assert_array_equal(banned.tokens_bn, np.repeat([[1], [2], [3]], n, axis=1))


def test_decode_with_constraint_mixed_rows():
  """A hand-written 2-state DFA per row: row 0 must alternate 3, 4, then EOS; row 1 must emit 5 then EOS."""
  v, eos = 8, 7
  # table[s, token] = next state, -1 = not allowed. States: 0 -> 3 -> 1 -> 4 -> 2 -> eos -> 6; 4 -> 5 -> 5 -> ...
  table = np.full((7, v), -1, np.int32)
  table[0, 3], table[1, 4], table[2, eos] = 1, 2, 6
  table[4, 5], table[5, eos] = 5, 6
  table[6, eos] = 6
  constraint = sampling.Constraint(jnp.asarray(table), jnp.asarray([0, 4]),
                                   allowed_fn=lambda t, s: t[s] >= 0, advance_fn=lambda t, s, tok: t[s, tok])
  logits = jnp.asarray(np.random.RandomState(0).randn(2, 6, v).astype(np.float32))
  out = jax.device_get(sampling.decode(_scripted_step(logits), logits[:, 0], jnp.zeros(()), jax.random.key(1),
                                       sampling.SamplingConfig(max_new_tokens=6, temperature=1.0),
                                       eos_ids=(eos,), pad_id=0, constraint=constraint))
  np.testing.assert_array_equal(out.tokens_bn, [[3, 4, eos, 0, 0, 0], [5, eos, 0, 0, 0, 0]])
  # Each constrained step had one allowed token: the sampling log-prob is log 1.
  np.testing.assert_allclose(out.sample_logprobs_bn, 0.0, atol=1e-6)


def test_policy_act(checkpoint):
  policy = Policy.from_pretrained(checkpoint[0], pad_to_multiple=256)  # one bucket: one compile for all types
  frames = np.random.RandomState(0).randint(0, 256, (3, 56, 56, 3), dtype=np.uint8)
  for prompt_type in PROMPT_TYPES:
    res = policy.act(frames, prompt_type, "sphere polyp")
    assert res.valid.all(), res.text
    assert res.action.shape == (3, 2) and set(res.action.ravel()) <= {-1, 0, 1}
    assert (res.bbox is not None) == (prompt_type == "ib")
    assert ((res.confidence > 0) & (res.confidence <= 1)).all()
    for r, text in enumerate(res.text):
      parsed = reference_parse(text, prompt_type)
      assert tuple(res.action[r]) == parsed.action
      if res.bbox is not None:
        assert tuple(res.bbox[r]) == parsed.bbox
  assert policy.sampler.vision_call == "ahead"  # the default on one device
  joint = Policy.from_pretrained(checkpoint[0], pad_to_multiple=256, vision_call="joint")
  want, got = joint.act(frames, "ib", "sphere polyp"), policy.act(frames, "ib", "sphere polyp")  # grammar on
  assert got.text == want.text and (got.action == want.action).all()
  np.testing.assert_allclose(got.confidence, want.confidence, rtol=1e-5)
  with pytest.raises(ValueError, match="prompt type"):
    policy.act(frames, "ix", "sphere polyp")
  with pytest.raises(TypeError, match="uint8"):
    policy.act(frames.astype(np.float32), "ia", "sphere polyp")


def test_device_copies_reuse_a_small_host_array_only_while_its_contents_are_the_same():
  """`DeviceCopies` (the Sampler's batch placement on one device): the same contents -> the same device copy;
  contents changed in place -> a new copy with the new values; large arrays and device arrays are placed every
  time; only the latest `max_entries` copies are kept."""
  copies = sampling.DeviceCopies(max_bytes=1024, max_entries=2)
  mask = np.ones((2, 8), np.int32)
  pixels = np.zeros((64, 8), np.float32)  # 2 KiB: over max_bytes
  ids = jnp.arange(16).reshape(2, 8)
  first = copies.put({"mask": mask, "pixels": pixels, "ids": ids})
  again = copies.put({"mask": mask.copy(), "pixels": pixels, "ids": ids})
  assert list(again) == ["mask", "pixels", "ids"] and isinstance(again["mask"], jax.Array)
  assert again["mask"] is first["mask"] and again["pixels"] is not first["pixels"]
  assert (copies.hits, copies.misses) == (1, 1)
  mask[0, 0] = 0  # the caller's array changed in place: its old copy must not be handed back
  changed = copies.put({"mask": mask})
  assert changed["mask"] is not first["mask"] and int(changed["mask"][0, 0]) == 0
  np.testing.assert_array_equal(np.asarray(first["mask"]), np.ones((2, 8)))  # the old copy is untouched
  copies.put({"mask": np.zeros((3,), np.int32)})  # a third small array: the oldest copy (all ones) goes
  assert copies.put({"mask": np.ones((2, 8), np.int32)})["mask"] is not first["mask"] and copies.misses == 4
  copies = sampling.DeviceCopies()
  for _ in range(16):  # on a CPU device_put aliases an aligned numpy buffer (~half of them): a kept copy must not
    host = np.ones((64, 16), np.int32)  # follow the caller's later writes
    kept = copies.put({"m": host})["m"]
    host[0, 0] = 7
    assert int(copies.put({"m": np.ones((64, 16), np.int32)})["m"][0, 0]) == 1 and int(kept[0, 0]) == 1
