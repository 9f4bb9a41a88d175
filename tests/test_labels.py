"""The paper's labelling rules on hand-computed cases, and the numpy reference vs the jittable twin."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from endovla_jax.data import labels as L
from endovla_jax.data.prompts import ACTIONS

HW = (400, 400)


def centred_box(u, v, w=10.0, h=10.0):
  return [u - w / 2, v - h / 2, w, h]


_action_jnp = jax.jit(jax.vmap(lambda b: L.action_for_box_jnp(b, HW)))
_cc_jnp = jax.jit(jax.vmap(lambda b, v: L.cc_label_jnp(b, v, HW)))


def both_actions(box, frame_hw=HW, fr_radius=None):
  ref = L.action_for_box(box, frame_hw, fr_radius)
  twin = tuple(int(a) for a in L.action_for_box_jnp(jnp.asarray(box, jnp.float32), frame_hw, fr_radius))
  assert ref == twin, (box, ref, twin)
  return ref


@pytest.mark.parametrize("u,v,expected", [
    (300, 100, (1, 1)),  # upper right (v smaller = above)
    (100, 100, (-1, 1)),  # upper left
    (100, 300, (-1, -1)),  # lower left
    (300, 300, (1, -1)),  # lower right
    (210, 190, (0, 0)),  # inside FR (distance 14.1)
    (228, 200, (0, 0)),  # distance 28 < 20*sqrt(2) = 28.28
    (228.5, 200, (1, 1)),  # distance 28.5 > r; on the horizontal axis -> tie goes up
    (220, 180, (1, 1)),  # exactly on the FR circle (20, 20): strict '<' -> outside
    (219.5, 180.5, (0, 0)),  # just inside: 19.5^2 * 2 = 760.5 < 800
    (200, 300, (1, -1)),  # on the vertical axis -> tie goes right
    (200, 200 - 40, (1, 1)),  # straight up, outside
    (160, 200, (-1, 1)),  # straight left, outside
])
def test_quadrants_and_focus_region(u, v, expected):
  assert both_actions(centred_box(u, v, 24, 16)) == expected


def test_fr_radius_scales_and_variants():
  assert L.fr_radius_px((400, 400)) == pytest.approx(20 * math.sqrt(2))
  assert L.fr_radius_px((200, 200)) == pytest.approx(10 * math.sqrt(2))
  # 15 px right of centre: inside at 400x400 (r = 28.3), outside at 200x200 (r = 14.1).
  assert both_actions(centred_box(215, 200), (400, 400)) == (0, 0)
  assert both_actions(centred_box(115, 100), (200, 200)) == (1, 1)
  # The paper's 18 px epsilon variant: 20 px off-centre is outside with 18, inside with the default.
  assert both_actions(centred_box(220, 200), fr_radius=18.0) == (1, 1)
  assert both_actions(centred_box(220, 200)) == (0, 0)
  eps = L.fr_radius_px(HW, L.LabelConfig(fr_radius_400=18.0))
  assert both_actions(centred_box(217, 200), fr_radius=eps) == (0, 0)


def test_actions_are_prompt_actions():
  rng = np.random.default_rng(0)
  for _ in range(50):
    box = list(rng.uniform(0, 300, 2)) + list(rng.uniform(1, 100, 2))
    assert L.action_for_box(box, HW) in ACTIONS


def ring(centre_uv, radius, n=8, start_deg=0.0, size=10.0):
  """Boxes of n markers on a circle, marker i at angle start + 360 i / n measured anticlockwise with y up."""
  a = np.radians(start_deg + 360.0 * np.arange(n) / n)
  u = centre_uv[0] + radius * np.cos(a)
  v = centre_uv[1] - radius * np.sin(a)
  return np.stack([u - size / 2, v - size / 2, np.full(n, size), np.full(n, size)], axis=1)


def both_cc(boxes, vis):
  ref = L.cc_label(boxes, vis, HW)
  twin = L.cc_label_jnp(jnp.asarray(boxes, jnp.float32), jnp.asarray(vis), HW)
  assert ref[0] == int(twin[0]) and ref[3] == bool(twin[3]), (ref, twin)
  assert ref[2] == tuple(int(a) for a in twin[2])
  np.testing.assert_allclose(ref[1], np.asarray(twin[1]), atol=1e-4)
  return ref


def test_cc_next_anticlockwise():
  # Ring centred right of the frame centre: marker 4 (at 180 deg, u = 160) is the nearest to the centre.
  boxes = ring((260, 200), 100)
  idx, box, action, valid = both_cc(boxes, np.ones(8, bool))
  assert valid and idx == 5  # 225 deg: u = 189.3, v = 270.7 -> lower left
  assert action == (-1, -1)
  np.testing.assert_allclose(box, boxes[5])


def test_cc_anticlockwise_is_in_image_view():
  # Current at the right of the ring (0 deg); anticlockwise on screen goes up (towards smaller v).
  boxes = ring((150, 200), 60)  # marker 0 at u = 210 is nearest to the centre
  idx, _, action, valid = both_cc(boxes, np.ones(8, bool))
  assert valid and idx == 1
  assert boxes[1][1] < boxes[0][1]  # the target is above the current marker on screen
  assert action == (-1, 1)  # marker 1 at (192.4, 157.6): left of and above the frame centre


def test_cc_missing_marker_skipped():
  boxes = ring((260, 200), 100)
  vis = np.ones(8, bool)
  vis[5] = False
  idx, box, action, valid = both_cc(boxes, vis)
  assert valid and idx == 6  # 270 deg: (260, 300) -> lower right
  assert action == (1, -1)


def test_cc_ring_partly_out_of_view():
  # Ring centred at the right edge: markers at 0, +-45 deg are outside the frame (invisible).
  boxes = ring((380, 200), 120)
  vis = np.ones(8, bool)
  vis[[0, 1, 7]] = False
  idx, _, action, valid = both_cc(boxes, vis)
  assert valid and idx == 5 and action == (1, -1)  # current 4 (u = 260), next 225 deg at (295.1, 284.9)
  # With 225 and 270 deg also hidden, the next visible one anticlockwise wraps past the hidden arc to 90 deg.
  vis[[5, 6]] = False
  idx, _, action, valid = both_cc(boxes, vis)
  assert valid and idx == 2 and action == (1, 1)  # (380, 80)


def test_cc_never_centre_action():
  boxes = ring((200, 200), 25)  # every marker is near the frame centre
  idx, _, action, valid = both_cc(boxes, np.ones(8, bool))
  assert valid and action != (0, 0)


def test_cc_too_few_or_degenerate():
  boxes = ring((260, 200), 100)
  vis = np.zeros(8, bool)
  vis[[2, 3]] = True
  assert both_cc(boxes, vis) == (-1, pytest.approx(np.zeros(4)), (0, 0), False)
  line = np.array([centred_box(100 + 50 * i, 200) for i in range(4)])
  assert both_cc(line, np.ones(4, bool))[3] is False


def test_numpy_and_jnp_agree_on_random_boxes():
  rng = np.random.default_rng(1)
  n = 3000
  xy = rng.uniform(-20, 400, (n, 2))
  wh = rng.uniform(0, 120, (n, 2))
  boxes = np.concatenate([xy, wh], 1)
  # Boxes near the FR too (continuous and on the half-pixel grid where exact-boundary centres occur).
  near = np.concatenate([rng.uniform(160, 240, (n, 2)), rng.uniform(0, 20, (n, 2))], 1)
  grid = np.round(near * 2) / 2
  for b in (boxes, near, grid):
    ref = np.array([L.action_for_box(x, HW) for x in b])
    np.testing.assert_array_equal(ref, np.asarray(_action_jnp(jnp.asarray(b, jnp.float32))))


def test_numpy_and_jnp_agree_on_random_rings():
  rng = np.random.default_rng(2)
  n, k = 300, 8
  all_boxes, all_vis = [], []
  for _ in range(n):
    b = ring(rng.uniform(50, 350, 2), rng.uniform(30, 160), k, rng.uniform(0, 360), rng.uniform(4, 20))
    b[:, :2] += rng.normal(0, 2.0, (k, 2))
    all_boxes.append(b)
    all_vis.append(rng.uniform(size=k) < rng.uniform(0.3, 1.0))
  boxes, vis = np.stack(all_boxes), np.stack(all_vis)
  idx, box, action, valid = (np.asarray(x) for x in _cc_jnp(jnp.asarray(boxes, jnp.float32), jnp.asarray(vis)))
  n_valid = 0
  for i in range(n):
    r_idx, r_box, r_action, r_valid = L.cc_label(boxes[i], vis[i], HW)
    assert (r_idx, r_valid, r_action) == (idx[i], valid[i], tuple(action[i])), i
    np.testing.assert_allclose(r_box, box[i], atol=1e-3)
    n_valid += r_valid
  assert n_valid > n // 2
