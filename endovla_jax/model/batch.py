"""Host-side bridge from the processor's collated arrays to the model's batch arrays.

The processor pads and stacks tokens and pixels; the model wants, in addition, everything that depends on the
image grids precomputed (M-RoPE position ids, per-patch rotary ids and image ids), so the jitted forward takes
arrays only. Keys follow the model's argument names (see `endovla_jax.model.qwen2vl`).
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from endovla_jax.model.config import Qwen2VLConfig
from endovla_jax.model.rope import get_rope_index, stacked_vision_patch_inputs, vision_patch_inputs


def model_batch(collated: Mapping[str, np.ndarray], cfg: Qwen2VLConfig, *, num_patches: int | None = None,
                layout: str = "auto") -> dict[str, np.ndarray]:
  """collated (processor.collate output) -> {input_ids_bt, attention_mask_bt, position_ids_3bt, rope_deltas_b,
  [loss_mask_bt], [pixel_values_np, image_pos_hw_n2, image_segment_n]}.

  layout: "stacked" (images of one size: (I, P, ...) arrays, attention per image — the cheap layout for
  simulator frames), "packed" ((N, ...) arrays with block-diagonal attention, any sizes; `num_patches` pads the
  patch axis with whole merge windows of image id -1 so batches with fewer patches share one compile), or
  "auto" (stacked when every image has the same grid and no padding is asked for)."""
  ids_bt = np.asarray(collated["input_ids"], np.int32)
  mask_bt = np.asarray(collated["attention_mask"], np.int32)
  grid = collated.get("image_grid_thw")
  has_images = grid is not None and len(grid) > 0
  merge = cfg.vision.spatial_merge_size
  pos_3bt, deltas_b = get_rope_index(ids_bt, grid if has_images else None, image_token_id=cfg.image_token_id,
                                     spatial_merge_size=merge, attention_mask_bt=mask_bt)
  out = {"input_ids_bt": ids_bt, "attention_mask_bt": mask_bt, "position_ids_3bt": pos_3bt,
         "rope_deltas_b": deltas_b}
  if "loss_mask" in collated:
    out["loss_mask_bt"] = np.asarray(collated["loss_mask"], np.int32)
  if has_images:
    pixels = np.asarray(collated["pixel_values"], np.float32)
    grid = np.asarray(grid).reshape(-1, 3)
    if layout == "auto":
      layout = "stacked" if num_patches is None and (grid == grid[0]).all() else "packed"
    if layout == "stacked":
      pos_ip2, seg_ip = stacked_vision_patch_inputs(grid, merge)
      out.update(pixel_values_np=pixels.reshape(seg_ip.shape + pixels.shape[1:]), image_pos_hw_n2=pos_ip2,
                 image_segment_n=seg_ip)
      return out
    if layout != "packed":
      raise ValueError(f"layout={layout!r}: expected 'auto', 'stacked' or 'packed'")
    pos_n2, seg_n = vision_patch_inputs(grid, merge, num_patches)
    if num_patches is not None and num_patches > len(pixels):
      if (num_patches - len(pixels)) % (merge * merge):
        raise ValueError(f"num_patches {num_patches}: padding must be whole {merge}x{merge} merge windows")
      pixels = np.concatenate([pixels, np.zeros((num_patches - len(pixels), pixels.shape[1]), np.float32)])
    out.update(pixel_values_np=pixels, image_pos_hw_n2=pos_n2, image_segment_n=seg_n)
  return out
