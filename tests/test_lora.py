"""LoRA: zero-init identity, frozen base under optax, adapters off == base, merge, PEFT export loaded by peft."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import peft
import pytest
import torch
from flax import nnx
from transformers import Qwen2VLForConditionalGeneration

from endovla_jax.model import config as config_lib
from endovla_jax.model import rope
from endovla_jax.model.hf_io import load_pretrained, save_pretrained
from endovla_jax.model.lora import (LoRAConfig, apply_lora, export_peft, merge_lora, set_lora_enabled,
                                    split_trainable, trainable_filter)
from endovla_jax.model.qwen2vl import image_inputs

IMG = 250
GRIDS = np.array([[1, 4, 4], [1, 4, 8]])
LORA = LoRAConfig(rank=4, alpha=8.0, train_merger=True)


def _batch():
  rs = np.random.RandomState(0)
  rows = [[5, 6, 252] + [IMG] * 4 + [253, 7, 8, 9, 10], [9, 252] + [IMG] * 8 + [253, 10]]
  t = max(map(len, rows))
  ids = np.full((2, t), 255)
  mask = np.zeros((2, t), np.int64)
  for i, r in enumerate(rows):
    ids[i, t - len(r):], mask[i, t - len(r):] = r, 1
  pixels = rs.randn(int(GRIDS.prod(1).sum()), 1176).astype(np.float32)
  pos, _ = rope.get_rope_index(ids, GRIDS, image_token_id=IMG, attention_mask_bt=mask)
  return dict(input_ids_bt=jnp.asarray(ids), attention_mask_bt=jnp.asarray(mask), pixel_values_np=jnp.asarray(pixels),
              position_ids_3bt=jnp.asarray(pos), **image_inputs(GRIDS))


@nnx.jit
def _forward(model, batch):
  return model(**batch)


def _logits(model, batch):
  return np.asarray(_forward(model, batch))


@pytest.fixture(scope="module")
def base(tmp_path_factory):
  """A random transformers checkpoint (untied head) and our model loaded from it."""
  cfg = config_lib.tiny(256, image_token_id=IMG, video_token_id=251, vision_start_token_id=252,
                        vision_end_token_id=253, eos_token_ids=(254, 255), pad_token_id=255,
                        tie_word_embeddings=False)
  path = str(tmp_path_factory.mktemp("base"))
  torch.manual_seed(0)
  hf = Qwen2VLForConditionalGeneration(cfg.to_hf())
  with torch.no_grad():
    for p in hf.parameters():
      p.add_(0.05 * torch.randn_like(p))
  hf.save_pretrained(path)
  model, cfg = load_pretrained(path)
  batch = _batch()
  return path, model, batch, _logits(model, batch)


@pytest.fixture(scope="module")
def trained(base):
  """LoRA (and the merger) trained a few Adam steps on next-token cross-entropy; base state kept for comparison."""
  _, model, batch, _ = base
  model = nnx.clone(model)
  base_state = jax.tree.map(np.asarray, nnx.state(model, nnx.Param))
  names = apply_lora(model, LORA, nnx.Rngs(1))
  graphdef, trainable, frozen = split_trainable(model, LORA)
  opt = optax.adam(1e-2)
  opt_state = opt.init(trainable)

  def loss_fn(trainable):
    logits = nnx.merge(graphdef, trainable, frozen)(**batch)
    targets = batch["input_ids_bt"][:, 1:]
    logp = jax.nn.log_softmax(logits[:, :-1].astype(jnp.float32))
    nll = -jnp.take_along_axis(logp, targets[..., None], axis=-1)[..., 0]
    weights = batch["attention_mask_bt"][:, 1:]
    return (nll * weights).sum() / weights.sum()

  @jax.jit
  def step(trainable, opt_state):
    loss, grads = jax.value_and_grad(loss_fn)(trainable)
    updates, opt_state = opt.update(grads, opt_state, trainable)
    return optax.apply_updates(trainable, updates), opt_state, loss

  losses = []
  for _ in range(4):
    trainable, opt_state, loss = step(trainable, opt_state)
    losses.append(float(loss))
  nnx.update(model, trainable)
  return model, base_state, names, losses


def test_zero_init_is_identity(base):
  _, model, batch, ref = base
  model = nnx.clone(model)
  names = apply_lora(model, LoRAConfig(), nnx.Rngs(0))
  assert len(names) == 7 * model.cfg.text.num_layers
  assert all(".language_model.layers." in n for n in names)
  # x A B with B = 0 adds exact zeros; a different compiled graph may still reorder float sums, hence no bit test.
  np.testing.assert_allclose(_logits(model, batch), ref, rtol=0, atol=1e-6 * np.abs(ref).max())


def test_default_trainable_state_is_lora_only(base):
  _, model, _, _ = base
  model = nnx.clone(model)
  apply_lora(model, LoRAConfig(), nnx.Rngs(0))
  _, trainable, frozen = split_trainable(model, LoRAConfig())
  variables = lambda state: jax.tree.leaves(state, is_leaf=lambda x: isinstance(x, nnx.Variable))
  assert all(isinstance(v, nnx.LoRAParam) for v in variables(trainable))
  assert not any(isinstance(v, nnx.LoRAParam) for v in variables(frozen))
  assert trainable_filter(LoRAConfig()) is nnx.LoRAParam


def test_training_changes_only_adapters_and_merger(trained):
  model, base_state, _, losses = trained
  assert losses[-1] < losses[0]
  after = nnx.to_flat_state(nnx.state(model, nnx.Param))
  before = dict(nnx.to_flat_state(base_state))
  changed_merger = False
  for path, var in after:
    value = np.asarray(var.get_value())
    if isinstance(var, nnx.LoRAParam):
      if path[-1] == "lora_b":
        assert np.abs(value).max() > 0, path
      continue
    if "merger" in path:
      changed_merger |= not np.array_equal(value, np.asarray(before[path].get_value()))
    else:
      np.testing.assert_array_equal(value, np.asarray(before[path].get_value()), err_msg=str(path))
  assert changed_merger


def test_disable_then_merge(base, trained):
  _, _, batch, _ = base
  model, base_state, _, _ = trained
  with_adapters = _logits(model, batch)
  model = nnx.clone(model)
  set_lora_enabled(model, False)
  # Adapters off == the base weights, with the trained merger (this run trains it); compare against a clean copy.
  reference = nnx.clone(base[1])
  nnx.update(reference, nnx.state(model, nnx.All(nnx.Param, nnx.PathContains("merger"), nnx.Not(nnx.LoRAParam))))
  ref = _logits(reference, batch)
  np.testing.assert_allclose(_logits(model, batch), ref, rtol=0, atol=1e-6 * np.abs(ref).max())
  set_lora_enabled(model, True)
  merged = merge_lora(model)
  assert not nnx.state(merged, nnx.LoRAParam)
  np.testing.assert_allclose(_logits(merged, batch), with_adapters, atol=1e-5)
  assert not np.allclose(with_adapters, base[3], atol=1e-3)


def _hf_logits(hf, batch):
  """transformers logits of the test batch, and its attention mask."""
  ids = np.asarray(batch["input_ids_bt"]).astype(np.int64)
  mask = np.asarray(batch["attention_mask_bt"]).astype(np.int64)
  with torch.no_grad():
    ref = hf(input_ids=torch.tensor(ids), attention_mask=torch.tensor(mask),
             pixel_values=torch.tensor(np.asarray(batch["pixel_values_np"])), image_grid_thw=torch.tensor(GRIDS),
             mm_token_type_ids=torch.tensor((ids == IMG).astype(np.int64))).logits.numpy()
  return ref, mask


def test_peft_export_loads_in_peft(base, trained, tmp_path):
  path, _, batch, _ = base
  model, _, names, _ = trained
  export_peft(model, LORA, str(tmp_path), base_model_name_or_path=path)
  hf = Qwen2VLForConditionalGeneration.from_pretrained(path, attn_implementation="eager")
  hf = peft.PeftModel.from_pretrained(hf, str(tmp_path)).eval()
  ref, mask = _hf_logits(hf, batch)
  ours = _logits(model, batch)
  diff = np.abs(ours - ref)[mask.astype(bool)].max()
  scale = max(1.0, float(np.abs(ref).max()))
  print(f"peft max abs diff {diff:.3e} (scale {scale:.2f}), {len(names)} adapters")
  assert diff <= 1e-4 * scale


def test_merged_weights_export_loads_in_transformers(base, trained, tmp_path):
  _, _, batch, _ = base
  model, _, _, _ = trained
  save_pretrained(merge_lora(model), str(tmp_path))
  hf = Qwen2VLForConditionalGeneration.from_pretrained(str(tmp_path), attn_implementation="eager").eval()
  ref, mask = _hf_logits(hf, batch)
  diff = np.abs(_logits(model, batch) - ref)[mask.astype(bool)].max()
  print(f"merged export max abs diff {diff:.3e}")
  assert diff <= 1e-4 * max(1.0, float(np.abs(ref).max()))


def test_load_peft_round_trips_adapters_and_reports_mismatches(tmp_path):
  from endovla_jax.model import lora
  from safetensors.numpy import load_file, save_file
  from endovla_jax.model import config as C
  from endovla_jax.model.qwen2vl import Qwen2VL
  cfg = C.tiny(64, image_token_id=60, video_token_id=58, vision_start_token_id=61, vision_end_token_id=62,
               eos_token_ids=(63,), pad_token_id=59, num_layers=1)
  src = Qwen2VL(cfg, rngs=nnx.Rngs(0))
  lcfg = lora.LoRAConfig(rank=4, alpha=8.0, train_merger=True)
  lora.apply_lora(src, lcfg, nnx.Rngs(1))
  for path, v in nnx.iter_graph(src):
    if isinstance(v, nnx.LoRAParam):
      v[...] = jax.random.normal(jax.random.key(len(str(path))), v[...].shape)
  src.visual.merger.ln_q.weight[...] = src.visual.merger.ln_q.weight[...] * 3.0
  lora.export_peft(src, lcfg, str(tmp_path / "a"))
  dst = Qwen2VL(cfg, rngs=nnx.Rngs(0))
  got = lora.load_peft(dst, str(tmp_path / "a"), rngs=nnx.Rngs(2))
  assert got.rank == 4 and got.alpha == 8.0 and got.train_merger
  ids = jnp.arange(12, dtype=jnp.int32)[None] % 50
  mask = jnp.ones_like(ids)
  np.testing.assert_array_equal(np.asarray(src(ids, mask)), np.asarray(dst(ids, mask)))
  np.testing.assert_array_equal(np.asarray(src.visual.merger.ln_q.weight[...]),
                                np.asarray(dst.visual.merger.ln_q.weight[...]))
  # A wrong shape and an unknown layer are both named.
  t = load_file(str(tmp_path / "a" / "adapter_model.safetensors"))
  key = next(k for k in t if k.endswith("q_proj.lora_A.weight"))
  t[key] = np.zeros((3, 3), np.float32)
  t["base_model.model.model.language_model.layers.9.mlp.up_proj.lora_A.weight"] = np.zeros((4, 128), np.float32)
  (tmp_path / "b").mkdir()
  save_file(t, str(tmp_path / "b" / "adapter_model.safetensors"))
  (tmp_path / "b" / "adapter_config.json").write_text((tmp_path / "a" / "adapter_config.json").read_text())
  with pytest.raises(ValueError, match=r"(?s)q_proj.lora_A.weight: shape \(3, 3\).*layers\.9\.mlp\.up_proj"):
    lora.load_peft(Qwen2VL(cfg, rngs=nnx.Rngs(0)), str(tmp_path / "b"), rngs=nnx.Rngs(2))
