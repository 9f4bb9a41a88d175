"""The paper's labelling rules (section 3.2, appendix A): a numpy reference and a jittable jnp twin.

Conventions (pixels of the frame, v grows downward):
  * box = [x, y, w, h], (x, y) the top-left corner; its centre is (x + w/2, y + h/2).
  * Focus region (FR): circle at the frame centre (W/2, H/2) of radius r = `fr_radius_px` (default 20*sqrt(2) at
    400x400, scaled with min(H, W) / 400; the paper also quotes 28 px and an 18 px epsilon).
  * PP/AR: [0, 0] iff ||centre(B) - centre(FR)|| < r, strictly. The comparison is on squared distances with a
    relative tolerance of 1e-6 so that a centre exactly on the circle (it happens: half-pixel centres can sit at
    distance exactly 20*sqrt(2)) is *outside* in both float32 and float64.
  * Quadrant action (a1, a2): a1 = +1 if the centre is right of the frame centre, a2 = +1 if it is above it
    (v smaller). Ties (centre exactly on an axis) go to the non-negative side: right (+1) and up (+1).
  * CC: algebraic least-squares circle fit (Kasa: minimise sum (x^2 + y^2 + D x + E y + F)^2) on the visible
    markers' box centres in y-up coordinates (x, -v); current = visible marker nearest the frame centre; target =
    the visible marker with the smallest positive anticlockwise angle (as seen in the image) from the current
    one around the fitted centre, so a missing marker is skipped. Label = (target index, its box, its quadrant
    action); CC has no [0, 0]. Fewer than 3 visible markers, or a degenerate fit (collinear centres), gives
    valid=False, index -1, a zero box and action (0, 0).
Action vectors are those of `endovla_jax.data.prompts.ACTIONS`.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from endovla_jax.data.prompts import ACTIONS

_REL_TOL = 1e-6
assert {(1, 1), (-1, 1), (-1, -1), (1, -1), (0, 0)} == set(ACTIONS)


@dataclasses.dataclass(frozen=True)
class LabelConfig:
  fr_radius_400: float = 20.0 * math.sqrt(2.0)  # FR radius at a 400x400 frame; 28.0 and 18.0 are paper variants
  ref_size: int = 400


def fr_radius_px(frame_hw: tuple[int, int], cfg: LabelConfig = LabelConfig()) -> float:
  """FR radius in pixels for a frame of (H, W), scaled from the 400x400 value."""
  return cfg.fr_radius_400 * min(frame_hw) / cfg.ref_size


# ------------------------------------------------------------------------------------------- numpy reference

def _quadrant(dx: float, dy_up: float) -> tuple[int, int]:
  return (1 if dx >= 0 else -1, 1 if dy_up >= 0 else -1)


def action_for_box(box_xywh, frame_hw: tuple[int, int], fr_radius: float | None = None) -> tuple[int, int]:
  """PP/AR label: (0, 0) inside the FR, else the quadrant of the box centre. `fr_radius` None = paper default."""
  x, y, w, h = (float(v) for v in box_xywh)
  r = fr_radius_px(frame_hw) if fr_radius is None else float(fr_radius)
  dx = x + 0.5 * w - 0.5 * frame_hw[1]
  dy_up = 0.5 * frame_hw[0] - (y + 0.5 * h)
  if dx * dx + dy_up * dy_up < r * r * (1.0 - _REL_TOL):
    return (0, 0)
  return _quadrant(dx, dy_up)


def fit_circle(x_n, y_n) -> tuple[float, float, float] | None:
  """Kasa algebraic circle fit -> (cx, cy, radius), or None if fewer than 3 points or degenerate.

  The degeneracy test is relative to unit-scale coordinates; `cc_label` scales pixels by half the frame size.
  """
  x, y = np.asarray(x_n, np.float64), np.asarray(y_n, np.float64)
  if x.size < 3:
    return None
  a = np.stack([x, y, np.ones_like(x)], axis=1)
  m = a.T @ a
  if abs(np.linalg.det(m)) <= 1e-9 * max(np.abs(m).max(), 1.0) ** 3:
    return None
  d, e, f = np.linalg.solve(m, a.T @ -(x * x + y * y))
  cx, cy = -0.5 * d, -0.5 * e
  return cx, cy, math.sqrt(max(cx * cx + cy * cy - f, 0.0))


def cc_label(marker_boxes_k4, visible_k, frame_hw: tuple[int, int]):
  """CC label -> (target_index, box_4, action, valid). See the module docstring for the rule."""
  boxes = np.asarray(marker_boxes_k4, np.float64).reshape(-1, 4)
  vis = np.asarray(visible_k, bool).reshape(-1)
  if vis.shape[0] != boxes.shape[0]:
    raise ValueError(f"cc_label: {boxes.shape[0]} boxes but {vis.shape[0]} visibility flags")
  invalid = (-1, np.zeros(4), (0, 0), False)
  idx = np.flatnonzero(vis)
  cx = boxes[:, 0] + 0.5 * boxes[:, 2] - 0.5 * frame_hw[1]  # relative to the frame centre, y up
  cy = 0.5 * frame_hw[0] - (boxes[:, 1] + 0.5 * boxes[:, 3])
  scale = 0.5 * max(frame_hw)  # same conditioning as the jnp twin
  fit = fit_circle(cx[idx] / scale, cy[idx] / scale)
  if fit is None:
    return invalid
  ox, oy = fit[0] * scale, fit[1] * scale
  current = idx[np.argmin(cx[idx] ** 2 + cy[idx] ** 2)]
  ang = np.arctan2(cy - oy, cx - ox)
  delta = np.mod(ang - ang[current], 2.0 * np.pi)
  delta = np.where(vis & (np.arange(len(vis)) != current) & (delta > 0), delta, np.inf)
  target = int(np.argmin(delta))
  if not np.isfinite(delta[target]):
    return invalid
  return target, boxes[target].copy(), _quadrant(cx[target], cy[target]), True


# ----------------------------------------------------------------------------------------------- jnp twin

def _quadrant_jnp(dx, dy_up):
  return jnp.stack([jnp.where(dx >= 0, 1, -1), jnp.where(dy_up >= 0, 1, -1)]).astype(jnp.int32)


def action_for_box_jnp(box_4: jax.Array, frame_hw: tuple[int, int], fr_radius: float | None = None) -> jax.Array:
  """Jittable `action_for_box` for one box -> int32 (2,). vmap for batches."""
  r = fr_radius_px(frame_hw) if fr_radius is None else fr_radius
  box_4 = jnp.asarray(box_4, jnp.float32)
  dx = box_4[0] + 0.5 * box_4[2] - 0.5 * frame_hw[1]
  dy_up = 0.5 * frame_hw[0] - (box_4[1] + 0.5 * box_4[3])
  inside = dx * dx + dy_up * dy_up < jnp.asarray(r, jnp.float32) ** 2 * (1.0 - _REL_TOL)
  return jnp.where(inside, jnp.zeros(2, jnp.int32), _quadrant_jnp(dx, dy_up))


def cc_label_jnp(marker_boxes_k4: jax.Array, visible_k: jax.Array, frame_hw: tuple[int, int]):
  """Jittable `cc_label` -> (target_index int32, box_4, action int32 (2,), valid bool)."""
  boxes = jnp.asarray(marker_boxes_k4, jnp.float32)
  vis = jnp.asarray(visible_k, bool)
  k = boxes.shape[0]
  cx = boxes[:, 0] + 0.5 * boxes[:, 2] - 0.5 * frame_hw[1]
  cy = 0.5 * frame_hw[0] - (boxes[:, 1] + 0.5 * boxes[:, 3])
  # Kasa fit as weighted normal equations (weights = visibility); coordinates scaled to ~1 for conditioning.
  scale = 0.5 * max(frame_hw)
  x, y, wt = cx / scale, cy / scale, vis.astype(jnp.float32)
  a_k3 = jnp.stack([x, y, jnp.ones_like(x)], axis=1)
  m = (a_k3 * wt[:, None]).T @ a_k3
  rhs = (a_k3 * wt[:, None]).T @ -(x * x + y * y)
  det = jnp.linalg.det(m)
  well_posed = (jnp.sum(vis) >= 3) & (jnp.abs(det) > 1e-9 * jnp.maximum(jnp.max(jnp.abs(m)), 1.0) ** 3)
  sol = jnp.linalg.solve(jnp.where(well_posed, m, jnp.eye(3)), rhs)
  ox, oy = -0.5 * sol[0] * scale, -0.5 * sol[1] * scale
  current = jnp.argmin(jnp.where(vis, cx * cx + cy * cy, jnp.inf))
  ang = jnp.arctan2(cy - oy, cx - ox)
  delta = jnp.mod(ang - ang[current], 2.0 * jnp.pi)
  delta = jnp.where(vis & (jnp.arange(k) != current) & (delta > 0), delta, jnp.inf)
  target = jnp.argmin(delta)
  valid = well_posed & jnp.isfinite(delta[target])
  box = jnp.where(valid, boxes[target], 0.0)
  action = jnp.where(valid, _quadrant_jnp(cx[target], cy[target]), 0)
  return jnp.where(valid, target, -1).astype(jnp.int32), box, action, valid
