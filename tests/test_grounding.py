"""The grounding aids for from-scratch models (endovla_jax.train.grounding): the warm-up's soft arg-max box against
numpy, the token layout against the M-RoPE positions the decoder gives the same image tokens, SFT's box read-out
loss against a numpy composition, and both inside an SFT run (the tower trained, then kept frozen; the read-out not
exported; a kill during the warm-up resumed bit-identically)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from safetensors.numpy import load_file

from endovla_jax.model.rope import get_rope_index
from endovla_jax.rl.rewards import box_iou
from endovla_jax.model.batch import model_batch
from endovla_jax.model.qwen2vl import Qwen2VL
from endovla_jax.train import grounding as G
from endovla_jax.train import pipeline, steps as S
from endovla_jax.train.config import BoxReadoutConfig, DataConfig, OptimConfig, VisionWarmupConfig
from endovla_jax.train.data import target_positions
from endovla_jax.train.run_dir import read_metrics

from conftest import run_killed_at_step, tiny_train_config
from test_train_steps import _cfg as _tiny_model_cfg, _collated


def _numpy_boxes(out_m5, image_m, xy_m2, cell_m2, n_images):
  boxes = np.zeros((n_images, 4))
  for i in range(n_images):
    sel = image_m == i
    s = out_m5[sel, 0]
    p = np.exp(s - s.max())
    p /= p.sum()
    centre = xy_m2[sel] + out_m5[sel, 1:3] * cell_m2[sel]
    size = (1.6 + 0.8 * out_m5[sel, 3:5]) * cell_m2[sel]
    boxes[i] = (p[:, None] * np.concatenate([centre, size], 1)).sum(0)
  return boxes


def test_soft_argmax_boxes_match_numpy_with_padding_tokens():
  grids = np.array([[1, 4, 6], [1, 8, 4]])  # two images of different shapes, merge 2: 6 and 8 tokens
  layout = G.token_layout(grids, 2, 6 + 8 + 2)  # two padding tokens at the end
  assert layout["token_image_m"].tolist() == [0] * 6 + [1] * 8 + [-1, -1]
  out = np.random.default_rng(0).normal(size=(16, 5)).astype(np.float32)
  got = G.soft_argmax_boxes(jnp.asarray(out), jnp.asarray(layout["token_image_m"]), jnp.asarray(layout["token_xy_m2"]),
                            jnp.asarray(layout["token_cell_m2"]), 2)
  want = _numpy_boxes(out, layout["token_image_m"], layout["token_xy_m2"], layout["token_cell_m2"], 2)
  np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-6)


def test_token_layout_matches_the_decoders_image_positions():
  """Token k of an image sits where M-RoPE puts the k-th image token: h = start + row, w = start + column."""
  grids = np.array([[1, 6, 10], [1, 4, 4]])
  merge, image_id = 2, 7
  n = [int(np.prod(g)) // merge ** 2 for g in grids]
  ids = np.array([[1, 2] + [image_id] * n[0] + [3, 4] + [image_id] * n[1] + [5]], np.int32)
  pos_3bt, _ = get_rope_index(ids, grids, image_token_id=image_id, spatial_merge_size=merge)
  layout = G.token_layout(grids, merge, sum(n))
  is_image = ids[0] == image_id
  h, w = pos_3bt[1, 0, is_image], pos_3bt[2, 0, is_image]
  for i, (_, gh, gw) in enumerate(grids // [1, merge, merge]):
    sel = layout["token_image_m"] == i
    rows, cols = h[sel] - h[sel].min(), w[sel] - w[sel].min()
    np.testing.assert_allclose(layout["token_xy_m2"][sel], np.stack([(cols + 0.5) / gw, (rows + 0.5) / gh], 1))
    np.testing.assert_allclose(layout["token_cell_m2"][sel], np.broadcast_to([1 / gw, 1 / gh], (sel.sum(), 2)))


def test_centre_box_iou_against_corner_reference():
  rng = np.random.default_rng(1)
  a = rng.uniform(0, 300, (50, 4)) + [0, 0, 5, 5]
  b = rng.uniform(0, 300, (50, 4)) + [0, 0, 5, 5]
  ta, tb = G.box_targets(a, [400] * 50, [300] * 50), G.box_targets(b, [400] * 50, [300] * 50)
  got = np.asarray(G.centre_box_iou(jnp.asarray(ta), jnp.asarray(tb)))
  np.testing.assert_allclose(got, [box_iou(x, y) for x, y in zip(a, b)], rtol=1e-4, atol=1e-6)


def test_readout_loss_is_answer_cross_entropy_plus_weighted_box_mse():
  cfg = _tiny_model_cfg()
  wrapper = G.ReadoutModel(Qwen2VL(cfg, rngs=nnx.Rngs(0)), cfg.text.hidden_size, rngs=nnx.Rngs(1))
  kernel = np.asarray(jax.random.normal(jax.random.key(2), (cfg.text.hidden_size, 4))) * 0.1
  bias = np.array([0.5, 0.4, 0.2, 0.1], np.float32)
  wrapper.box_readout.kernel[...], wrapper.box_readout.bias[...] = jnp.asarray(kernel), jnp.asarray(bias)
  host = model_batch(_collated(np.random.default_rng(0)), cfg)
  pos_bk, mask_bk = target_positions(host["loss_mask_bt"], 8)
  box_b4 = np.array([[0.3, 0.6, 0.2, 0.25], [0.7, 0.2, 0.1, 0.15]], np.float32)
  batch = {k: jnp.asarray(v) for k, v in host.items() if k != "rope_deltas_b"}
  batch.update(target_pos_bk=jnp.asarray(pos_bk), target_mask_bk=jnp.asarray(mask_bk), gt_box_b4=jnp.asarray(box_b4))
  loss, aux = G.readout_sft_loss(7.0)(wrapper, batch)
  ce, _ = S.sft_loss(wrapper.model, batch)
  hidden_bkd = np.asarray(S.target_hidden(wrapper.model, batch, batch["target_pos_bk"]))
  sq = [((hidden_bkd[r, k] @ kernel + bias - box_b4[r]) ** 2).mean()
        for r in range(2) for k in range(pos_bk.shape[1]) if mask_bk[r, k]]
  np.testing.assert_allclose(float(aux["ce"]), float(ce), rtol=1e-6)
  np.testing.assert_allclose(float(aux["box_mse"]), np.mean(sq), rtol=1e-5)
  np.testing.assert_allclose(float(loss), float(ce) + 7.0 * np.mean(sq), rtol=1e-5)
  assert float(aux["answer_tokens"]) == mask_bk.sum()


def _warmup_cfg(dataset_dir, **kw):
  return tiny_train_config(dataset_dir, eval_at_end=False,
                           sft=OptimConfig(lr=1e-3, schedule="cosine", batch_size=4, max_steps=2, trainable="full"),
                           data=DataConfig(source="jsonl", path=str(dataset_dir), cache_tower_features=True),
                           vision_warmup=VisionWarmupConfig(steps=3, batch_size=4),
                           box_readout=BoxReadoutConfig(weight=10.0), **kw)


def _tower(tensors):
  return {k: v for k, v in tensors.items() if k.startswith("visual.") and "merger" not in k}


@pytest.fixture(scope="module")
def warmup_run(disc_dataset_dir, tmp_path_factory):
  run_dir = tmp_path_factory.mktemp("warmup_run")
  pipeline.run(_warmup_cfg(disc_dataset_dir), run_dir)
  return run_dir


def test_warm_up_trains_the_tower_and_sft_keeps_it(warmup_run, disc_dataset_dir, tmp_path):
  rows = read_metrics(warmup_run, "vision_warmup")
  assert [r["step"] for r in rows] == [1, 2, 3]
  assert all(np.isfinite(r["loss"]) for r in rows)
  assert (warmup_run / "curves_vision_warmup.png").exists()
  [held_out] = read_metrics(warmup_run, "vision_warmup_eval")
  assert 0.0 <= held_out["iou"] <= 1.0
  exported = load_file(str(warmup_run / "model" / "sft" / "model.safetensors"))
  # The warm-up alone, from the same start: its tower is the exported one, bit for bit (SFT did not move it) ...
  ctx = pipeline.build(_warmup_cfg(disc_dataset_dir), tmp_path)
  model = pipeline.load_model(ctx)
  initial = load_file(str(ctx.model_dir / "model.safetensors"))
  pipeline.warm_up_vision(ctx, model, pipeline.train_examples(ctx))
  from endovla_jax.model.hf_io import save_pretrained
  save_pretrained(model, str(tmp_path / "warmed"))
  warmed = load_file(str(tmp_path / "warmed" / "model.safetensors"))
  for k, v in _tower(exported).items():
    np.testing.assert_array_equal(v, warmed[k], err_msg=k)
  # ... which the warm-up changed, while SFT trained the merger and the decoder.
  assert any(not np.array_equal(v, initial[k]) for k, v in _tower(warmed).items())
  merger = [k for k in exported if "merger" in k]
  assert merger and any(not np.array_equal(exported[k], warmed[k]) for k in merger)
  # The read-out trained alongside (its loss logged) and stayed out of the export: a plain Qwen2-VL checkpoint.
  sft_rows = read_metrics(warmup_run, "sft")
  assert all(r["box_mse"] > 0 and r["loss"] > r["ce"] for r in sft_rows)
  assert not [k for k in exported if "readout" in k] and exported.keys() == initial.keys()


def test_killed_warm_up_resumes_bit_identically(warmup_run, disc_dataset_dir, tmp_path, monkeypatch):
  cfg = dataclasses.replace(_warmup_cfg(disc_dataset_dir), checkpoint_every=2)
  run_killed_at_step(monkeypatch, lambda: pipeline.run(cfg, tmp_path), 3)  # warm-up step 3, after its step-2 save
  assert (tmp_path / "checkpoints" / "vision_warmup" / "2").exists()
  assert not (tmp_path / "checkpoints" / "sft").exists()
  pipeline.run(dataclasses.replace(cfg, resume=True), tmp_path)
  a = load_file(str(warmup_run / "model" / "sft" / "model.safetensors"))
  b = load_file(str(tmp_path / "model" / "sft" / "model.safetensors"))
  assert a.keys() == b.keys()
  for k in a:
    np.testing.assert_array_equal(a[k], b[k], err_msg=k)
