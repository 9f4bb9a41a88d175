"""HF checkpoint I/O: our save_pretrained loads in transformers with the same logits; bad checkpoints fail clearly."""

import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from flax import nnx
from safetensors import safe_open
from safetensors.numpy import load_file, save_file
from transformers import Qwen2VLForConditionalGeneration

from endovla_jax.model import config as config_lib
from endovla_jax.model import rope
from endovla_jax.model.hf_io import load_pretrained, save_pretrained
from endovla_jax.model.qwen2vl import Qwen2VL, image_inputs

IMG = 250
GRIDS = np.array([[1, 4, 4], [1, 4, 6]])


def _cfg(**kw):
  return config_lib.tiny(256, image_token_id=IMG, video_token_id=251, vision_start_token_id=252,
                         vision_end_token_id=253, eos_token_ids=(254, 255), pad_token_id=255, **kw)


def _batch():
  rs = np.random.RandomState(0)
  rows = [[5, 6, 252] + [IMG] * 4 + [253, 7, 8], [9, 252] + [IMG] * 6 + [253, 10]]
  t = max(map(len, rows))
  ids = np.full((2, t), 255)
  mask = np.zeros((2, t), np.int64)
  for i, r in enumerate(rows):
    ids[i, t - len(r):], mask[i, t - len(r):] = r, 1
  return ids, mask, rs.randn(int(GRIDS.prod(1).sum()), 1176).astype(np.float32)


@nnx.jit
def _forward(model, ids, mask, pixels, pos_hw, segment, position_ids):
  return model(ids, mask, pixels, pos_hw, segment, position_ids)


def _ours(model, ids, mask, pixels):
  pos, _ = rope.get_rope_index(ids, GRIDS, image_token_id=IMG, attention_mask_bt=mask)
  return np.asarray(_forward(model, jnp.asarray(ids), jnp.asarray(mask), jnp.asarray(pixels),
                             *image_inputs(GRIDS).values(), jnp.asarray(pos)))


def _perturb(model, seed):
  """Our init is small (std 0.02, norms 1): add noise so the comparison exercises every weight."""
  state = nnx.state(model, nnx.Param)
  leaves, treedef = jax.tree.flatten(state)
  keys = jax.random.split(jax.random.key(seed), len(leaves))
  leaves = [x + 0.05 * jax.random.normal(k, x.shape, x.dtype) for x, k in zip(leaves, keys)]
  nnx.update(model, jax.tree.unflatten(treedef, leaves))


def _torch(path, ids, mask, pixels):
  hf = Qwen2VLForConditionalGeneration.from_pretrained(path, attn_implementation="eager").eval()
  with torch.no_grad():
    return hf(input_ids=torch.tensor(ids), attention_mask=torch.tensor(mask), pixel_values=torch.tensor(pixels),
              image_grid_thw=torch.tensor(GRIDS),
              mm_token_type_ids=torch.tensor((ids == IMG).astype(np.int64))).logits.numpy()


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
  """An untied random Flax model saved with our save_pretrained."""
  model = Qwen2VL(_cfg(tie_word_embeddings=False), rngs=nnx.Rngs(0))
  _perturb(model, 0)
  path = str(tmp_path_factory.mktemp("saved"))
  save_pretrained(model, path)
  return model, path


def _close(a, b, mask):
  scale = max(1.0, float(np.abs(b).max()))
  diff = np.abs(a - b)[mask.astype(bool)].max()
  print(f"max abs diff {diff:.3e} (scale {scale:.2f})")
  assert diff <= 1e-4 * scale


def test_round_trip_through_transformers(saved):
  model, path = saved
  ids, mask, pixels = _batch()
  _close(_ours(model, ids, mask, pixels), _torch(path, ids, mask, pixels), mask)
  reloaded, cfg = load_pretrained(path)
  assert cfg == model.cfg
  np.testing.assert_array_equal(_ours(reloaded, ids, mask, pixels), _ours(model, ids, mask, pixels))


def test_tied_and_sharded_save(tmp_path):
  model = Qwen2VL(_cfg(), rngs=nnx.Rngs(1))
  _perturb(model, 1)
  save_pretrained(model, str(tmp_path), max_shard_bytes=200_000)
  assert os.path.isfile(tmp_path / "model.safetensors.index.json")
  assert len(list(tmp_path.glob("model-*-of-*.safetensors"))) > 1
  ids, mask, pixels = _batch()
  _close(_ours(model, ids, mask, pixels), _torch(str(tmp_path), ids, mask, pixels), mask)
  reloaded, _ = load_pretrained(str(tmp_path))
  np.testing.assert_array_equal(_ours(reloaded, ids, mask, pixels), _ours(model, ids, mask, pixels))


def test_in_memory_names_and_bf16_params(saved, tmp_path):
  model, path = saved
  shutil.copy(os.path.join(path, "config.json"), tmp_path)
  tensors = load_file(os.path.join(path, "model.safetensors"))
  renamed = {("model.language_model." + k[len("model."):] if k.startswith("model.") else
              "model." + k if k.startswith("visual.") else k): v for k, v in tensors.items()}
  save_file(renamed, str(tmp_path / "model.safetensors"))
  loaded, cfg = load_pretrained(str(tmp_path), dtype="bfloat16", param_dtype="bfloat16")
  assert loaded.language_model.layers[0].self_attn.q_proj.kernel[...].dtype == jnp.bfloat16
  ids, mask, pixels = _batch()
  ref = _ours(model, ids, mask, pixels)
  ours = _ours(loaded, ids, mask, pixels).astype(np.float32)
  assert np.abs(ours - ref)[mask.astype(bool)].max() < 0.05 * np.abs(ref).max()
  # A bf16 model saves BF16 tensors (as hub checkpoints are) and reloads bit-identically.
  save_pretrained(loaded, str(tmp_path / "bf16"))
  with safe_open(str(tmp_path / "bf16" / "model.safetensors"), "numpy") as f:
    assert f.get_tensor("model.norm.weight").dtype == jnp.bfloat16
  again, _ = load_pretrained(str(tmp_path / "bf16"), dtype="bfloat16", param_dtype="bfloat16")
  np.testing.assert_array_equal(_ours(again, ids, mask, pixels), _ours(loaded, ids, mask, pixels))
  # The run config's kernel choices reach the loaded model (train.config.load_options -> load_pretrained).
  from endovla_jax.train.config import ModelConfig, load_options
  fused, fused_cfg = load_pretrained(str(tmp_path / "bf16"), **load_options(ModelConfig(
      dtype="bfloat16", param_dtype="bfloat16", prefill_kernels="mosaic", decode_kernels="xla",
      batched_decode_attention="pallas")))
  assert (fused_cfg.prefill_kernels, fused_cfg.decode_kernels) == ("mosaic", "xla")
  assert fused_cfg.batched_decode_attention == fused.language_model.batched_decode_attention == "pallas"
  assert fused.language_model.layers[0].mlp.kernels == fused.visual.blocks[0].mlp.kernels == "mosaic"


def test_bad_tensors_listed_in_one_error(saved, tmp_path):
  _, path = saved
  shutil.copy(os.path.join(path, "config.json"), tmp_path)
  tensors = load_file(os.path.join(path, "model.safetensors"))
  del tensors["model.layers.1.mlp.up_proj.weight"]
  tensors["visual.blocks.0.attn.qkv.weight"] = np.zeros((3, 3), np.float32)
  tensors["model.layers.0.self_attn.extra.weight"] = np.zeros((2,), np.float32)
  save_file(tensors, str(tmp_path / "model.safetensors"))
  with pytest.raises(ValueError) as err:
    load_pretrained(str(tmp_path))
  msg = str(err.value)
  assert "missing tensors (1): model.layers.1.mlp.up_proj.weight" in msg
  assert "unexpected tensors (1): model.layers.0.self_attn.extra.weight" in msg
  assert "visual.blocks.0.attn.qkv.weight: file (3, 3), expected (192, 64)" in msg


def test_other_architecture_rejected(saved, tmp_path):
  _, path = saved
  with open(os.path.join(path, "config.json")) as f:
    cfg = json.load(f)
  cfg.update(model_type="qwen2_5_vl", architectures=["Qwen2_5_VLForConditionalGeneration"])
  (tmp_path / "config.json").write_text(json.dumps(cfg))
  with pytest.raises(ValueError, match=r"config.json: expected a Qwen2-VL config.*qwen2_5_vl"):
    load_pretrained(str(tmp_path))


def test_no_weights_or_config(tmp_path, saved):
  with pytest.raises(FileNotFoundError, match="no config.json"):
    load_pretrained(str(tmp_path))
  shutil.copy(os.path.join(saved[1], "config.json"), tmp_path)
  (tmp_path / "pytorch_model.bin").write_bytes(b"")
  with pytest.raises(FileNotFoundError, match="pickled checkpoints"):
    load_pretrained(str(tmp_path))


def test_presets_match_transformers_shapes():
  """Our presets converted to transformers configs instantiate models with the published parameter counts."""
  for preset, expected_billion in ((config_lib.qwen2vl_2b, 2.21), (config_lib.qwen2vl_7b, 8.29)):
    hf = preset().to_hf()
    with torch.device("meta"):
      n = sum(p.numel() for p in Qwen2VLForConditionalGeneration(hf).parameters())
    assert abs(n / 1e9 - expected_billion) < 0.01, (preset.__name__, n)
    assert config_lib.Qwen2VLConfig.from_hf(hf) == preset()


def test_hub_style_2b_config_matches_preset(tmp_path):
  """The Qwen2-VL-2B-Instruct config.json layout (transformers 4.x: text fields at top level, `rope_scaling` of
  type mrope, `in_chans`) with its generation_config.json reads as our 2B preset."""
  config = {
      "architectures": ["Qwen2VLForConditionalGeneration"], "model_type": "qwen2_vl", "attention_dropout": 0.0,
      "bos_token_id": 151643, "eos_token_id": 151645, "vision_start_token_id": 151652,
      "vision_end_token_id": 151653, "vision_token_id": 151654, "image_token_id": 151655,
      "video_token_id": 151656, "hidden_act": "silu", "hidden_size": 1536, "initializer_range": 0.02,
      "intermediate_size": 8960, "max_position_embeddings": 32768, "max_window_layers": 28,
      "num_attention_heads": 12, "num_hidden_layers": 28, "num_key_value_heads": 2, "rms_norm_eps": 1e-06,
      "rope_theta": 1000000.0, "sliding_window": 32768, "tie_word_embeddings": True, "torch_dtype": "bfloat16",
      "transformers_version": "4.41.2", "use_cache": True, "use_sliding_window": False, "vocab_size": 151936,
      "vision_config": {"depth": 32, "embed_dim": 1280, "mlp_ratio": 4, "num_heads": 16, "in_chans": 3,
                        "hidden_size": 1536, "patch_size": 14, "spatial_merge_size": 2, "spatial_patch_size": 14,
                        "temporal_patch_size": 2},
      "rope_scaling": {"type": "mrope", "mrope_section": [16, 24, 24]}}
  generation = {"bos_token_id": 151643, "pad_token_id": 151643, "do_sample": True,
                "eos_token_id": [151645, 151643], "temperature": 0.1, "top_p": 0.001, "top_k": 1}
  (tmp_path / "config.json").write_text(json.dumps(config))
  (tmp_path / "generation_config.json").write_text(json.dumps(generation))
  cfg = config_lib.Qwen2VLConfig.from_pretrained_dir(str(tmp_path))
  assert cfg == config_lib.qwen2vl_2b()
  assert cfg.eos_token_ids == (151645, 151643) and cfg.pad_token_id == 151643
