"""Grounding aids for models trained from scratch (the `tiny` preset): the vision warm-up (before SFT, the vision
tower learns to find the target with a box-regression head on the training frames' GT boxes) and SFT's box read-out
(an auxiliary regression of the box from the decoder's answer states, `ReadoutModel`).

Why: the paper fine-tunes Qwen2-VL, whose vision tower arrives pretrained (grounding data included); the `tiny`
preset starts from random weights, and SFT's cross-entropy on digit tokens reaches the tower only through the
decoder. Measured in session 8 (PP, 224 px, the tiny preset's 2-layer 64-wide tower): trained through SFT alone the
whole model localises the polyp to a median centre error of 24 px (I_b IoU 0.21); the same tower with this head
reaches 6.5 px on the held-out frames in 1000 steps of 8 frames, and SFT from it (tower frozen, 3 decoder layers)
reaches IoU 0.36-0.39 (conf/optim/tiny.yaml); with I_b weighted and 5000 steps, 0.50, and with the read-out 0.53.

The head is training-only: per merged visual token a score, a centre offset and a size; the box is the
score-softmax-weighted mean over each image's tokens (a soft arg-max, so the tower has to say *which* token holds
the target and where in it). The read-out is a linear map of the last hidden state at every answer position. Both
are training-only: exported checkpoints are plain Qwen2-VL. Coordinates are fractions of the frame.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from endovla_jax.model.processor import Processor, image_grid_thw
from endovla_jax.rl.rewards import iou_xywh
from endovla_jax.train import steps as S

Array = jax.Array

# The arrays a warm-up step takes (`grounding_batch`).
BATCH_KEYS = ("pixel_values_np", "image_pos_hw_n2", "image_segment_n", "token_image_m", "token_xy_m2",
              "token_cell_m2", "gt_box_b4")


def is_tower_weight(path, _value) -> bool:
  """An nnx filter: the vision tower's own weights (patch embedding and ViT blocks), not the merger, of a Qwen2VL
  or of a module holding one (`ReadoutModel.model`). The warm-up trains these and the merger;
  `vision_warmup.freeze` keeps these fixed in SFT."""
  start = 1 if path and path[0] == "model" else 0
  return len(path) > start + 1 and path[start] == "visual" and path[start + 1] in ("patch_embed", "blocks")


# Initial box of a token (offset 0) in grid cells: 1.6 cells wide/high, scaled by 0.8 cells per unit of the head.
SIZE_BIAS_CELLS, SIZE_SCALE_CELLS = 1.6, 0.8


class BoxHead(nnx.Module):
  """Merged visual tokens (M, D) -> per token (score, dx, dy, w, h), in grid-cell units."""

  def __init__(self, dim: int, *, rngs: nnx.Rngs):
    self.proj = nnx.Linear(dim, 5, rngs=rngs)

  def __call__(self, tokens_md: Array) -> Array:
    return self.proj(tokens_md.astype(jnp.float32))


class GroundingModel(nnx.Module):
  """A model's vision tower (shared, not copied) and a box head: the module the warm-up trains."""

  def __init__(self, visual: nnx.Module, dim: int, *, rngs: nnx.Rngs):
    self.visual = visual
    self.head = BoxHead(dim, rngs=rngs)

  def __call__(self, batch: dict[str, Array]) -> Array:
    """-> boxes (B, 4) as (cx, cy, w, h) fractions of each frame."""
    tokens_md = self.visual(batch["pixel_values_np"], batch["image_pos_hw_n2"], batch["image_segment_n"])
    return soft_argmax_boxes(self.head(tokens_md), batch["token_image_m"], batch["token_xy_m2"],
                             batch["token_cell_m2"], batch["gt_box_b4"].shape[0])


def soft_argmax_boxes(out_m5: Array, image_m: Array, xy_m2: Array, cell_m2: Array, n_images: int) -> Array:
  """Per-token head outputs -> one box per image: the softmax over the image's tokens of their scores weights
  each token's box (its centre plus offset, its size). Tokens of image id -1 (padding) get no weight."""
  valid_m = image_m >= 0
  seg_m = jnp.where(valid_m, image_m, n_images)  # padding into an extra segment, dropped below
  score_m = jnp.where(valid_m, out_m5[:, 0], -jnp.inf)
  top = jax.ops.segment_max(score_m, seg_m, num_segments=n_images + 1)
  w_m = jnp.where(valid_m, jnp.exp(score_m - top[seg_m]), 0.0)
  norm = jax.ops.segment_sum(w_m, seg_m, num_segments=n_images + 1)
  p_m = w_m / jnp.maximum(norm[seg_m], 1e-30)
  centre_m2 = xy_m2 + out_m5[:, 1:3] * cell_m2
  size_m2 = (SIZE_BIAS_CELLS + SIZE_SCALE_CELLS * out_m5[:, 3:5]) * cell_m2
  box_m4 = jnp.concatenate([centre_m2, size_m2], axis=-1) * p_m[:, None]
  return jax.ops.segment_sum(box_m4, seg_m, num_segments=n_images + 1)[:n_images]


def token_layout(grids_i3: np.ndarray, merge: int, n_tokens: int) -> dict[str, np.ndarray]:
  """Host side: for the M merged tokens of a batch's images (processor order: images in turn, each raster over its
  merged grid), the image each belongs to (-1 past the last image), its cell centre and cell size as fractions."""
  image_m = np.full((n_tokens,), -1, np.int32)
  xy_m2 = np.zeros((n_tokens, 2), np.float32)
  cell_m2 = np.ones((n_tokens, 2), np.float32)
  start = 0
  for i, (t, h, w) in enumerate(np.asarray(grids_i3).reshape(-1, 3)):
    gh, gw = h // merge, w // merge
    row, col = np.divmod(np.arange(t * gh * gw) % (gh * gw), gw)
    end = start + len(row)
    if end > n_tokens:
      raise ValueError(f"the images' grids {grids_i3.tolist()} hold more than the {n_tokens} merged tokens given")
    image_m[start:end] = i
    xy_m2[start:end] = np.stack([(col + 0.5) / gw, (row + 0.5) / gh], axis=1)
    cell_m2[start:end] = (1.0 / gw, 1.0 / gh)
    start = end
  return {"token_image_m": image_m, "token_xy_m2": xy_m2, "token_cell_m2": cell_m2}


def box_targets(bbox_b4: np.ndarray, width_b: Sequence[int], height_b: Sequence[int]) -> np.ndarray:
  """Pixel boxes (x, y, w, h) -> (cx, cy, w, h) as fractions of each frame."""
  b = np.asarray(bbox_b4, np.float32)
  scale = np.stack([width_b, height_b, width_b, height_b], axis=1).astype(np.float32)
  return np.concatenate([b[:, :2] + b[:, 2:] / 2, b[:, 2:]], axis=1) / scale


def grounding_loss(model: GroundingModel, batch: dict[str, Array]) -> tuple[Array, dict[str, Array]]:
  """Mean squared error of the (cx, cy, w, h) fractions, plus the batch's mean IoU (logged)."""
  pred_b4 = model(batch)
  loss = jnp.mean(jnp.square(pred_b4 - batch["gt_box_b4"]))
  return loss, {"iou": jnp.mean(centre_box_iou(pred_b4, batch["gt_box_b4"]))}


def centre_box_iou(a_b4: Array, b_b4: Array) -> Array:
  """IoU of (cx, cy, w, h) boxes: rewards.iou_xywh on their corner form (0 for a box without area)."""
  corner = lambda x: jnp.concatenate([x[:, :2] - x[:, 2:] / 2, x[:, 2:]], axis=-1)
  return iou_xywh(corner(a_b4), corner(b_b4))


@dataclasses.dataclass(frozen=True)
class FrameSet:
  """The distinct frames (with a GT box) of some examples: one example index per frame, for a Batcher."""
  example_index: np.ndarray

  @classmethod
  def from_examples(cls, examples: Sequence[Any]) -> "FrameSet":
    seen, keep = set(), []
    for i, e in enumerate(examples):
      key = (e.image_path, e.flip)
      if key in seen or e.sample.bbox is None:
        continue
      seen.add(key)
      keep.append(i)
    return cls(np.asarray(keep, np.int64))

  def __len__(self) -> int:
    return len(self.example_index)


def grounding_batch(batch: dict[str, np.ndarray], examples: Sequence[Any], processor: Processor, merge: int
                    ) -> dict[str, np.ndarray]:
  """A Batcher batch (pixels of its rows' frames) -> the warm-up's arrays: pixels, per-patch ids, per-token
  layout and the frames' target boxes."""
  ex = [examples[int(i)] for i in batch["example_index_b"]]
  grids = np.stack([np.asarray(image_grid_thw(e.sample.height, e.sample.width, processor.image_config))
                    for e in ex])
  out = {k: batch[k] for k in ("pixel_values_np", "image_pos_hw_n2", "image_segment_n")}
  n_patches = int(np.prod(batch["image_segment_n"].shape))
  out.update(token_layout(grids, merge, n_patches // (merge * merge)))
  out["gt_box_b4"] = box_targets(batch["gt_bbox_b4"], [e.sample.width for e in ex], [e.sample.height for e in ex])
  return out


# ----------------------------------------------------------------------------------------------------------------
# SFT's box read-out: an auxiliary regression from the decoder's answer states
# ----------------------------------------------------------------------------------------------------------------

class ReadoutModel(nnx.Module):
  """A Qwen2VL (shared, not copied) and a linear box read-out of its last hidden states: what SFT trains when
  `box_readout.weight` > 0. Training-only, like the warm-up head: SFT exports `.model`."""

  def __init__(self, model: nnx.Module, dim: int, *, rngs: nnx.Rngs):
    self.model = model
    # Zero kernel: the read-out starts as a constant box, so its first gradients go to itself, not into the decoder.
    self.box_readout = nnx.Linear(dim, 4, kernel_init=nnx.initializers.zeros_init(), rngs=rngs)


def readout_sft_loss(weight: float):
  """SFT's loss with the read-out: answer cross-entropy plus `weight` x the mean squared error of the (cx, cy, w,
  h) fractions (`gt_box_b4`) the read-out predicts from the hidden state at *every* scored answer position.

  Why: digits are a discrete, non-linear code of a coordinate, so cross-entropy tells a decoder trained from scratch
  little about how far off a box is; the regression gives its answer states a dense, metric target (the box must be
  linearly present from the first answer token on), which the digit logits then read."""

  def loss_fn(wrapper: ReadoutModel, batch: dict[str, Array]) -> tuple[Array, dict[str, Array]]:
    pos_bk, mask_bk = batch["target_pos_bk"], batch["target_mask_bk"]
    hidden_bkd = S.target_hidden(wrapper.model, batch, pos_bk)
    ce = S.answer_cross_entropy(S.hidden_logprobs(wrapper.model, hidden_bkd, batch, pos_bk), mask_bk)
    pred_bk4 = wrapper.box_readout(hidden_bkd.astype(jnp.float32))
    m_bk1 = mask_bk.astype(jnp.float32)[..., None]
    mse = (jnp.square(pred_bk4 - batch["gt_box_b4"][:, None]) * m_bk1).sum() / jnp.maximum(4.0 * m_bk1.sum(), 1.0)
    return ce + weight * mse, {"answer_tokens": m_bk1.sum(), "ce": ce, "box_mse": mse}

  return loss_fn
