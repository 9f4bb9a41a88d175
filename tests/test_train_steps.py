"""The SFT / GRPO update steps on a tiny random Qwen2-VL: frozen weights stay bit-identical, non-finite batches are
skipped, the reference policy is the adapters-off model, and GRPO sequences get generation's positions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from endovla_jax.model import config as C
from endovla_jax.model import lora as L
from endovla_jax.model.batch import model_batch
from endovla_jax.model.qwen2vl import Qwen2VL
from endovla_jax.model.rope import get_rope_index
from endovla_jax.train import pipeline, steps as S

VOCAB, IMG, VS, VE, EOS, PAD = 64, 60, 61, 62, 63, 59
GRID = np.array([1, 4, 4])  # 16 patches -> 4 merged image tokens


def _cfg():
  return C.tiny(VOCAB, image_token_id=IMG, video_token_id=58, vision_start_token_id=VS, vision_end_token_id=VE,
                eos_token_ids=(EOS, PAD), pad_token_id=PAD, num_layers=1)


def _collated(rng, b=2, text=12, answer=4, left_pad=(0, 3)):
  rows, masks, loss = [], [], []
  length = 1 + 1 + 4 + 1 + text + answer + max(left_pad)
  for i in range(b):
    toks = [5, VS] + [IMG] * 4 + [VE] + list(rng.integers(0, 50, text + answer))
    pad = length - len(toks)
    rows.append([PAD] * pad + toks)
    masks.append([0] * pad + [1] * len(toks))
    loss.append([0] * (length - answer) + [1] * answer)
  return {"input_ids": np.asarray(rows, np.int32), "attention_mask": np.asarray(masks, np.int32),
          "loss_mask": np.asarray(loss, np.int32), "image_grid_thw": np.tile(GRID, (b, 1)).astype(np.int32),
          "pixel_values": rng.standard_normal((b * 16, 1176)).astype(np.float32)}


@pytest.fixture(scope="module")
def setup():
  cfg = _cfg()
  model = Qwen2VL(cfg, rngs=nnx.Rngs(0))
  L.apply_lora(model, L.LoRAConfig(rank=4, alpha=8), nnx.Rngs(1))
  # Non-zero B so that adapters change the output (fresh adapters are an exact no-op).
  for path, v in nnx.iter_graph(model):
    if isinstance(v, nnx.LoRAParam) and path[-1] == "lora_b":
      v[...] = 0.05 * jax.random.normal(jax.random.key(len(path)), v[...].shape)
  batch = {k: jnp.asarray(v) for k, v in model_batch(_collated(np.random.default_rng(0)), cfg).items()
           if k != "rope_deltas_b"}
  graphdef, tr, rng, frozen = nnx.split(model, nnx.LoRAParam, nnx.RngState, ...)
  tx, _ = S.make_optimizer(1e-2, "constant", 10)
  step = S.make_update_step(graphdef, tx, S.sft_loss)
  return dict(cfg=cfg, model=model, batch=batch, graphdef=graphdef, tr=tr, rng=rng, frozen=frozen, tx=tx, step=step)


def _copy(tree):
  return jax.tree.map(lambda x: np.array(x, copy=True), tree)


def test_sft_steps_leave_base_weights_bit_identical(setup):
  s = setup
  tr, opt, rng = jax.tree.map(jnp.copy, s["tr"]), s["tx"].init(s["tr"]), s["rng"]
  frozen_before, tr_before = _copy(s["frozen"]), _copy(tr)
  losses = []
  for _ in range(3):
    tr, opt, rng, m = s["step"](tr, opt, rng, s["frozen"], s["batch"])
    losses.append(float(m["loss"]))
  for a, b in zip(jax.tree.leaves(frozen_before), jax.tree.leaves(s["frozen"])):
    np.testing.assert_array_equal(a, np.asarray(b))
  changed = [not np.array_equal(a, np.asarray(b)) for a, b in zip(jax.tree.leaves(tr_before), jax.tree.leaves(tr))]
  assert all(changed)
  assert losses[-1] < losses[0]
  # The optimizer state holds moments of the adapters only.
  n_opt = sum(x.size for x in jax.tree.leaves(opt) if hasattr(x, "size") and x.ndim > 0)
  n_tr = sum(x.size for x in jax.tree.leaves(tr))
  assert n_opt == 2 * n_tr


def test_non_finite_batch_is_skipped_and_training_continues(setup):
  s = setup
  tr, opt, rng = jax.tree.map(jnp.copy, s["tr"]), s["tx"].init(s["tr"]), s["rng"]
  bad = dict(s["batch"], pixel_values_np=s["batch"]["pixel_values_np"].at[0, 0].set(jnp.nan))
  before = _copy(tr)
  tr, opt, rng, m = s["step"](tr, opt, rng, s["frozen"], bad)
  assert int(m["skipped"]) == 1 and not np.isfinite(float(m["loss"]))
  for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(tr)):
    np.testing.assert_array_equal(a, np.asarray(b))
  tr, opt, rng, m = s["step"](tr, opt, rng, s["frozen"], s["batch"])
  assert int(m["skipped"]) == 0 and np.isfinite(float(m["loss"]))
  assert any(not np.array_equal(a, np.asarray(b)) for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(tr)))


def test_answer_position_loss_equals_the_full_sequence_loss(setup):
  """The loss over gathered answer positions (logits at K slots) is the full-sequence masked loss, and the
  positions are those where the loss mask scores the next token (a plain-numpy check)."""
  from endovla_jax.train.data import target_positions
  s = setup
  loss_mask = np.asarray(s["batch"]["loss_mask_bt"])
  pos_bk, mask_bk = target_positions(loss_mask, 8)
  for r in range(loss_mask.shape[0]):
    assert pos_bk[r, mask_bk[r] > 0].tolist() == [t for t in range(loss_mask.shape[1] - 1) if loss_mask[r, t + 1]]
  with pytest.raises(ValueError, match="answer slots"):
    target_positions(loss_mask, 2)
  full, _ = S.sft_loss(s["model"], s["batch"])
  gathered, aux = S.sft_loss(s["model"], dict(s["batch"], target_pos_bk=jnp.asarray(pos_bk),
                                              target_mask_bk=jnp.asarray(mask_bk)))
  np.testing.assert_allclose(float(gathered), float(full), rtol=1e-6)
  assert float(aux["answer_tokens"]) == loss_mask[:, 1:].sum()
  # GRPO's form: the last 5 positions only, the rest 0.
  t = loss_mask.shape[1]
  tail_bk = jnp.broadcast_to(jnp.arange(t - 6, t - 1), (loss_mask.shape[0], 5))
  full_bt = np.asarray(S.next_token_logprobs(s["model"], s["batch"]))
  part_bt = np.asarray(S.next_token_logprobs(s["model"], dict(s["batch"], target_pos_bk=tail_bk)))
  np.testing.assert_allclose(part_bt[:, -5:], full_bt[:, -5:], atol=1e-5)
  assert not part_bt[:, :-5].any()


def test_reference_logprobs_are_the_adapters_off_model(setup):
  s = setup
  model = s["model"]
  L.set_lora_enabled(model, False)
  graphdef_ref = nnx.split(model, nnx.LoRAParam, nnx.RngState, ...)[0]
  base = L.merge_lora(model)  # adapters disabled: merge folds nothing in -> the plain base model
  L.set_lora_enabled(model, True)
  state = (s["tr"], s["rng"], s["frozen"])
  ref = S.sequence_logprobs(graphdef_ref, state, s["batch"])
  base_graphdef, base_state = nnx.split(base)
  expected = S.sequence_logprobs(base_graphdef, (base_state,), s["batch"])
  np.testing.assert_allclose(np.asarray(ref), np.asarray(expected), atol=1e-5)
  pol = S.sequence_logprobs(s["graphdef"], state, s["batch"])
  assert np.abs(np.asarray(pol) - np.asarray(ref)).max() > 1e-4  # the adapters do change the policy


def test_assembled_sequences_match_get_rope_index():
  cfg = _cfg()
  rng = np.random.default_rng(1)
  prompt = model_batch(_collated(rng, b=3, answer=0, left_pad=(0, 2, 5)), cfg)
  tokens = rng.integers(0, 50, (3, 5)).astype(np.int32)
  mask = np.array([[1, 1, 1, 1, 1], [1, 1, 0, 0, 0], [1, 0, 0, 0, 0]], np.int32)
  seq = pipeline.assemble_sequences(prompt, tokens, mask)
  ref_pos, _ = get_rope_index(seq["input_ids_bt"], np.tile(GRID, (3, 1)), image_token_id=IMG,
                              attention_mask_bt=seq["attention_mask_bt"])
  valid = seq["attention_mask_bt"].astype(bool)
  np.testing.assert_array_equal(seq["position_ids_3bt"][:, valid], ref_pos[:, valid])
  t = prompt["input_ids_bt"].shape[1]
  np.testing.assert_array_equal(seq["completion_mask_bt"][:, t - 1:], mask)
  assert seq["completion_mask_bt"][:, :t - 1].sum() == 0


def test_repeat_groups_keeps_images_separate():
  cfg = _cfg()
  prompt = model_batch(_collated(np.random.default_rng(2), b=2), cfg)
  prompt["gt_action_b2"] = np.array([[1, 1], [-1, -1]], np.int32)
  rep = pipeline.repeat_groups(prompt, 3)
  assert rep["input_ids_bt"].shape[0] == 6
  np.testing.assert_array_equal(rep["gt_action_b2"][:3], np.tile([[1, 1]], (3, 1)))
  np.testing.assert_array_equal(rep["pixel_values_np"][1], prompt["pixel_values_np"][0])
  np.testing.assert_array_equal(rep["pixel_values_np"][4], prompt["pixel_values_np"][1])
  assert rep["position_ids_3bt"].shape == (3, 6, prompt["input_ids_bt"].shape[1])


def test_model_rng_streams_round_trip_through_checkpoint_json():
  state = nnx.state(nnx.Rngs(dropout=3, params=7))
  nnx.Rngs(dropout=3, params=7)  # unrelated instance: restoring must not depend on it
  data = pipeline._rng_to_json(state)
  back = pipeline._rng_from_json(state, data)
  for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(back)):
    if pipeline._is_key(a):
      np.testing.assert_array_equal(jax.random.key_data(a), jax.random.key_data(b))
    else:
      np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  assert len(data) == len(jax.tree.leaves(state)) == 4
