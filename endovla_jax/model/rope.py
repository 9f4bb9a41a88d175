"""Rotary position embeddings of Qwen2-VL: M-RoPE for the decoder, 2D axial RoPE for the ViT.

Host side (numpy, shape-dependent, run by the processor / data pipeline):
  `get_rope_index`      -> decoder position ids (3, B, T) and rope deltas (B,), as transformers' `get_rope_index`.
  `vision_patch_inputs` -> per-patch (h, w) rotary ids in 2x2 merge-window order and per-patch image ids
                           (packed layout; `stacked_vision_patch_inputs` for equal-size images).
Device side (jnp, jittable):
  `text_position_ids`, `mrope_cos_sin`, `vision_cos_sin`, `apply_rotary`.
"""

from __future__ import annotations

import numpy as np
import jax
import jax.numpy as jnp

Array = jax.Array


# --- host side ------------------------------------------------------------------------------------------------

def get_rope_index(input_ids_bt: np.ndarray, image_grid_thw: np.ndarray | None, *, image_token_id: int,
                   spatial_merge_size: int = 2,
                   attention_mask_bt: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
  """M-RoPE position ids, exactly as transformers 5 `Qwen2VLModel.get_rope_index` (images only).

  Over the unpadded tokens of each row: text tokens get t = h = w = a running index; a run of image tokens
  (`image_token_id`, one run per image, in `image_grid_thw` order across the flattened batch) gets
  t = start, h = start + merged row, w = start + merged column with start = the running index; text resumes
  at the image block's max + 1. Padding positions (attention_mask 0) get 0.

  Returns (position_ids (3, B, T) int32, rope_deltas (B,) int32) with rope_delta = max position + 1 - (number
  of unpadded tokens): the position of the n-th unpadded token generated later is n + rope_delta.
  """
  input_ids_bt = np.asarray(input_ids_bt)
  b, t = input_ids_bt.shape
  mask_bt = np.ones_like(input_ids_bt, bool) if attention_mask_bt is None else np.asarray(attention_mask_bt) != 0
  grids = iter(np.asarray(image_grid_thw).reshape(-1, 3).tolist() if image_grid_thw is not None else [])
  position_ids = np.zeros((3, b, t), np.int32)
  deltas = np.zeros((b,), np.int32)
  for i in range(b):
    is_image = input_ids_bt[i][mask_bt[i]] == image_token_id
    chunks, pos, j, n = [], 0, 0, len(is_image)
    while j < n:
      k = j
      while k < n and is_image[k] == is_image[j]:
        k += 1
      if not is_image[j]:
        chunks.append(np.broadcast_to(np.arange(pos, pos + k - j), (3, k - j)))
        pos += k - j
      else:
        # A run of image tokens may hold several consecutive images: take grids until the run is covered.
        covered = 0
        while covered < k - j:
          try:
            gt, gh, gw = next(grids)
          except StopIteration:
            raise ValueError(f"row {i}: more image tokens than images in image_grid_thw") from None
          gh, gw = gh // spatial_merge_size, gw // spatial_merge_size
          tt, hh, ww = np.meshgrid(np.arange(gt), np.arange(gh), np.arange(gw), indexing="ij")
          block = np.stack([tt.ravel(), hh.ravel(), ww.ravel()]) + pos
          chunks.append(block)
          covered += block.shape[1]
          pos = int(block.max()) + 1
        if covered != k - j:
          raise ValueError(f"row {i}: an image-token run of length {k - j} does not match image_grid_thw")
      j = k
    llm = np.concatenate(chunks, axis=1) if chunks else np.zeros((3, 0), np.int64)
    position_ids[:, i, mask_bt[i]] = llm
    deltas[i] = (int(llm.max()) + 1 if llm.size else 0) - n
  if next(grids, None) is not None:
    raise ValueError("image_grid_thw has more images than the input ids hold image-token runs")
  return position_ids, deltas


def stacked_vision_patch_inputs(image_grid_thw: np.ndarray,
                                spatial_merge_size: int = 2) -> tuple[np.ndarray, np.ndarray]:
  """For I images of one grid: rotary ids (I, P, 2) and image ids (I, P) of zeros (the per-image layout; pixels
  reshape from (I * P, 1176) to (I, P, 1176))."""
  grids = np.asarray(image_grid_thw).reshape(-1, 3)
  if len(grids) == 0 or (grids != grids[0]).any():
    raise ValueError(f"stacked layout needs at least one image and all grids equal, got {grids.tolist()}")
  pos_p2, _ = vision_patch_inputs(grids[:1], spatial_merge_size)
  return np.broadcast_to(pos_p2, (len(grids),) + pos_p2.shape).copy(), np.zeros((len(grids), len(pos_p2)), np.int32)


def vision_patch_inputs(image_grid_thw: np.ndarray, spatial_merge_size: int = 2,
                        num_patches: int | None = None) -> tuple[np.ndarray, np.ndarray]:
  """Per-patch 2D rotary ids (N, 2) = (row, col) in merge-window order and image ids (N,) for block attention.

  Patches of all images are concatenated in `image_grid_thw` order (as the image processor emits them). If
  `num_patches` exceeds the real count, the tail is padding: rotary ids 0 and image id -1 (attends nowhere, is
  attended by nothing), so batches can be bucketed to a static patch count.
  """
  pos, seg = [], []
  for idx, (gt, gh, gw) in enumerate(np.asarray(image_grid_thw).reshape(-1, 3).tolist()):
    m = spatial_merge_size
    hh, ww = np.meshgrid(np.arange(gh), np.arange(gw), indexing="ij")
    # (h/m, m, w/m, m) -> (h/m, w/m, m, m): the 2x2 windows that the merger folds are contiguous.
    hh = hh.reshape(gh // m, m, gw // m, m).transpose(0, 2, 1, 3).ravel()
    ww = ww.reshape(gh // m, m, gw // m, m).transpose(0, 2, 1, 3).ravel()
    pos.append(np.tile(np.stack([hh, ww], -1), (gt, 1)))
    seg.append(np.full((gt * gh * gw,), idx))
  pos_n2 = np.concatenate(pos).astype(np.int32) if pos else np.zeros((0, 2), np.int32)
  seg_n = np.concatenate(seg).astype(np.int32) if seg else np.zeros((0,), np.int32)
  if num_patches is not None:
    if num_patches < len(seg_n):
      raise ValueError(f"num_patches {num_patches} < {len(seg_n)} patches in image_grid_thw")
    pad = num_patches - len(seg_n)
    pos_n2 = np.concatenate([pos_n2, np.zeros((pad, 2), np.int32)])
    seg_n = np.concatenate([seg_n, np.full((pad,), -1, np.int32)])
  return pos_n2, seg_n


# --- device side ----------------------------------------------------------------------------------------------

def text_position_ids(attention_mask_bt: Array, offset_b: Array | None = None) -> Array:
  """Text-only positions (3, B, T): running index over unpadded tokens (+ offset_b), 0 at padding."""
  mask = attention_mask_bt.astype(jnp.int32)
  pos_bt = jnp.cumsum(mask, axis=1) - 1
  if offset_b is not None:
    pos_bt = pos_bt + offset_b[:, None]
  pos_bt = jnp.where(mask > 0, pos_bt, 0)
  return jnp.broadcast_to(pos_bt[None], (3,) + pos_bt.shape)


def _inv_freq(dim: int, theta: float) -> Array:
  return 1.0 / (theta ** (jnp.arange(0, dim, 2, dtype=jnp.float32) / dim))


def mrope_cos_sin(position_ids_3bt: Array, head_dim: int, theta: float,
                  mrope_section: tuple[int, ...]) -> tuple[Array, Array]:
  """M-RoPE cos/sin (B, T, head_dim) in fp32: frequency chunk i (sizes mrope_section) uses axis i % 3."""
  freqs_3btf = position_ids_3bt.astype(jnp.float32)[..., None] * _inv_freq(head_dim, theta)
  bounds = np.cumsum((0,) + tuple(mrope_section))
  freqs_btf = jnp.concatenate(
      [freqs_3btf[i % 3, :, :, bounds[i]:bounds[i + 1]] for i in range(len(mrope_section))], axis=-1)
  emb = jnp.concatenate([freqs_btf, freqs_btf], axis=-1)
  return jnp.cos(emb), jnp.sin(emb)


def vision_cos_sin(pos_hw_n2: Array, head_dim: int, theta: float) -> tuple[Array, Array]:
  """2D axial RoPE cos/sin (..., N, head_dim) in fp32: rows' frequencies, then columns', then both again."""
  freqs_n2f = pos_hw_n2.astype(jnp.float32)[..., None] * _inv_freq(head_dim // 2, theta)
  freqs_nf = freqs_n2f.reshape(*freqs_n2f.shape[:-2], -1)
  emb = jnp.concatenate([freqs_nf, freqs_nf], axis=-1)
  return jnp.cos(emb), jnp.sin(emb)


def apply_rotary(x: Array, cos: Array, sin: Array) -> Array:
  """x * cos + rotate_half(x) * sin, with cos/sin broadcast over the head axis (second to last of x)."""
  cos, sin = cos[..., None, :], sin[..., None, :]
  x1, x2 = jnp.split(x, 2, axis=-1)
  rotated = jnp.concatenate([-x2, x1], axis=-1)
  return x * cos + rotated * sin
