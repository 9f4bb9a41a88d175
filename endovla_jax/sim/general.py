"""General-scene tracking tasks (paper Table 4): zero-shot transfer to non-endoscopic scenes with sequential targets.

The same robot and tip camera as the endoscope tasks look at a flat textured board ahead of the tip (slightly
tilted, at a random distance) instead of a lumen. Tasks:
  corl   the letters C, O, R, L and a star icon in a row on paper, followed in that order (5 targets)
  fruit  a watermelon slice, an apple, a pear and a banana on a wooden table, scattered, followed in that order (4)
  hole   a dark hole in a grassy, earthy field (1)
Glyphs are rendered once at import with OpenCV's built-in Hershey font (no font files) into a small coverage atlas
that the ray caster samples bilinearly; fruits and the hole are analytic 2D shapes. GT boxes come from the rendered
per-pixel target id, as for the endoscope tasks.

Sequence logic (inside the env step): the current target advances to the next once it has stayed inside the focus
region (FR: its visible box centre within the FR radius) for `hold_steps` consecutive env steps; the reset frame does
not count. `State.info` adds to `sim.env`'s entries:
  target ()             the current target (index into `SEQUENCES[task]`; stays at the last one when complete)
  seq_success (K,)      per-target success: held in the FR for hold_steps steps, in order
  seq_complete ()       every target done (the episode ends there)
  hold ()               consecutive steps the current target has been in the FR
  cc_visited ()         targets completed so far (the closed-loop code's "visited in order" counter)
Episodes last at most 200 steps (paper Table 4). `make_env("corl")` etc. after importing this module (the
evaluation app does); the prompt names of the targets are `prompts.GENERAL_TARGET_NAMES`.

  python -m endovla_jax.sim.general [--out docs/general_frames.png]   # contact sheet
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from mujoco import mjx

from endovla_jax.data import labels
from endovla_jax.data.prompts import GENERAL_TARGET_NAMES
from endovla_jax.sim import env as E
from endovla_jax.sim import render as R
from endovla_jax.sim import robot as rb
from endovla_jax.sim.render import _dot3, _normalize, _smoothstep, fbm, value_noise
from endovla_jax.sim.scene import Draws

GENERAL_TASKS = ("corl", "fruit", "hole")
# Table 4's column labels of each task's targets, in sequence order.
SEQUENCES: dict[str, tuple[str, ...]] = {"corl": ("C", "O", "R", "L", "Icon"), "fruit": ("W", "A", "P", "B"),
                                         "hole": ("Hole",)}
MAX_STEPS = 200


@dataclasses.dataclass(frozen=True)
class BoardConfig:
  """Ranges `(lo, hi)` are sampled uniformly per env; lengths in metres, angles in degrees."""
  distance: tuple[float, float] = (0.045, 0.06)   # board distance ahead of the straight tip camera
  tilt_deg: tuple[float, float] = (0.0, 12.0)     # board normal's angle from the camera axis (random direction)
  layout_offset: float = 0.008                    # layout centre: uniform in a disc of this radius on the board
  light_power: tuple[float, float] = (0.5, 0.9)   # the endoscope's light at the camera (1 = unit at 5 cm)
  room_light: tuple[float, float] = (0.3, 0.6)    # uniform ambient light of the room
  # corl: a row of glyphs
  glyph_height: tuple[float, float] = (0.009, 0.013)
  glyph_spacing: tuple[float, float] = (0.014, 0.019)  # centre to centre along the row
  row_angle_deg: float = 20.0                     # row direction uniform in +-this
  glyph_angle_deg: float = 10.0                   # each glyph's rotation uniform in +-this
  # fruit: four fruits on a jittered ring, in random places
  fruit_radius: tuple[float, float] = (0.006, 0.0085)
  fruit_ring: tuple[float, float] = (0.018, 0.025)
  fruit_angle_deg: float = 25.0
  # hole
  hole_radius: tuple[float, float] = (0.007, 0.011)
  hole_offset: tuple[float, float] = (0.004, 0.03)  # distance of the hole from the camera axis on the board
  hole_azimuth_deg: tuple[float, float] = (0.0, 360.0)  # its direction on the board, 0 = image right, 90 = up
  hole_irregularity: tuple[float, float] = (0.05, 0.15)


@dataclasses.dataclass(frozen=True)
class GeneralEnvConfig(E.FrameGeometry):
  task: str = "corl"
  max_steps: int | None = None          # None: 200 (paper Table 4)
  hold_steps: int = 3                   # k: consecutive steps in the FR that complete a target
  # The same camera; its auto exposure aims lower than in the lumen: lit boards are brighter than mucosa and
  # saturated fruit colours would wash out at the endoscope's mid-grey target.
  render: R.RenderConfig = R.RenderConfig(ae_target=0.35)
  board: BoardConfig = BoardConfig()
  robot: rb.RobotConfig = rb.RobotConfig()
  fr_radius: float = E.EnvConfig.fr_radius
  stop_eps: float = E.EnvConfig.stop_eps
  init_theta: float = 0.0
  render_frames: bool = True
  board_margin: float = 0.01            # the tip camera must stay this far (m) in front of the nearest board

  def __post_init__(self):
    if self.task not in GENERAL_TASKS:
      raise ValueError(f"GeneralEnvConfig.task={self.task!r}; expected one of {GENERAL_TASKS}")
    if self.hold_steps < 1:
      raise ValueError(f"GeneralEnvConfig.hold_steps={self.hold_steps}; expected >= 1")

  @property
  def episode_steps(self) -> int:
    return self.max_steps if self.max_steps is not None else MAX_STEPS


@struct.dataclass
class Board:
  """One env's board scene (a pytree). World frame as `sim.scene`; board coordinates (a, b) in metres along
  (t1, t2), which the straight camera sees as image right and up."""
  task: str = struct.field(pytree_node=False)
  origin_3: jax.Array
  normal_3: jax.Array        # towards the camera
  t1_3: jax.Array
  t2_3: jax.Array
  tex_offset_3: jax.Array
  bg_rgb_3: jax.Array
  ink_rgb_3: jax.Array       # corl letters
  light_power: jax.Array
  room_light: jax.Array
  centres_k2: jax.Array      # target centres in board coordinates
  size_k: jax.Array          # corl: glyph height; fruit / hole: radius
  angle_k: jax.Array         # rotation in the board plane, radians
  harm_amp_h: jax.Array      # hole boundary harmonics
  harm_phase_h: jax.Array

  @property
  def num_targets(self) -> int:
    return len(SEQUENCES[self.task])


def target_centres(board: Board) -> jax.Array:
  """World-frame centres of the K targets, (K, 3)."""
  c = board.centres_k2
  return board.origin_3 + c[:, :1] * board.t1_3 + c[:, 1:] * board.t2_3


# -------------------------------------------------------------------------------------------------- layouts

def sample_board(key: jax.Array, task: str, cfg: BoardConfig = BoardConfig(), tip_z: float = 0.02) -> Board:
  """A random board scene for `task` (pure; vmap over keys for a batch). `tip_z`: the straight tip's z."""
  if task not in GENERAL_TASKS:
    raise ValueError(f"unknown general task {task!r}; expected one of {GENERAL_TASKS}")
  dr = Draws(key, 64)
  k = len(SEQUENCES[task])
  deg = math.pi / 180.0
  tilt = dr.uniform(cfg.tilt_deg) * deg
  tilt_dir = dr.uniform((0.0, 2.0 * math.pi))
  # Normal towards the camera (-z), tilted; t1 ~ -x (image right of the straight camera), t2 = n x t1 ~ +y (up).
  normal = jnp.stack([jnp.sin(tilt) * jnp.cos(tilt_dir), jnp.sin(tilt) * jnp.sin(tilt_dir), -jnp.cos(tilt)])
  right = jnp.array([-1.0, 0.0, 0.0])
  t1 = _normalize(right - normal * _dot3(right, normal))
  t2 = jnp.cross(normal, t1)
  origin = jnp.stack([0.0, 0.0, tip_z + dr.uniform(cfg.distance)])
  r0, phi0 = cfg.layout_offset * jnp.sqrt(dr.uniform((0.0, 1.0))), dr.uniform((0.0, 2.0 * math.pi))
  layout_c = r0 * jnp.stack([jnp.cos(phi0), jnp.sin(phi0)])

  if task == "corl":
    row = dr.uniform((-cfg.row_angle_deg * deg, cfg.row_angle_deg * deg))
    spacing = dr.uniform(cfg.glyph_spacing)
    along = (jnp.arange(k) - 0.5 * (k - 1)) * spacing
    centres = layout_c + along[:, None] * jnp.stack([jnp.cos(row), jnp.sin(row)])
    centres = centres + dr.uniform((-0.1 * spacing, 0.1 * spacing), (k, 2))
    size = jnp.full((k,), dr.uniform(cfg.glyph_height))
    angle = row + dr.uniform((-cfg.glyph_angle_deg * deg, cfg.glyph_angle_deg * deg), (k,))
  elif task == "fruit":
    ring = dr.uniform(cfg.fruit_ring)
    slots = dr.uniform((0.0, 2.0 * math.pi)) + 2.0 * math.pi * jnp.arange(k) / k + dr.uniform((-0.25, 0.25), (k,))
    order = jnp.argsort(dr.uniform((0.0, 1.0), (k,)))  # which fruit sits in which slot: order is not spatial
    slots = slots[order]
    centres = layout_c + ring * jnp.stack([jnp.cos(slots), jnp.sin(slots)], axis=-1)
    size = dr.uniform(cfg.fruit_radius, (k,))
    angle = dr.uniform((-cfg.fruit_angle_deg * deg, cfg.fruit_angle_deg * deg), (k,))
  else:
    off, az = dr.uniform(cfg.hole_offset), dr.uniform(cfg.hole_azimuth_deg) * deg
    centres = (off * jnp.stack([jnp.cos(az), jnp.sin(az)]))[None]
    size = dr.uniform(cfg.hole_radius, (1,))
    angle = jnp.zeros((1,))
  h = 3
  harm_amp = dr.uniform(cfg.hole_irregularity) * dr.dirichlet_ones(h)
  harm_phase = dr.uniform((0.0, 2.0 * math.pi), (h,))

  bg = {"corl": ((0.88, 0.87, 0.82), (0.98, 0.97, 0.93)),   # paper
        "fruit": ((0.42, 0.28, 0.16), (0.58, 0.40, 0.25)),  # wood
        "hole": ((0.24, 0.42, 0.10), (0.36, 0.56, 0.18))}[task]  # grass
  ink = dr.uniform(((0.05, 0.05, 0.06), (0.2, 0.18, 0.4)))
  return Board(task=task, origin_3=origin, normal_3=normal, t1_3=t1, t2_3=t2,
               tex_offset_3=dr.uniform((0.0, 256.0), (3,)), bg_rgb_3=dr.uniform(bg) ** 2.2, ink_rgb_3=ink ** 2.2,
               light_power=dr.uniform(cfg.light_power), room_light=dr.uniform(cfg.room_light),
               centres_k2=centres.astype(jnp.float32), size_k=size, angle_k=angle,
               harm_amp_h=harm_amp, harm_phase_h=harm_phase)


# --------------------------------------------------------------------------------------------------- glyphs

GLYPH_TEX = 64        # atlas resolution per glyph
GLYPH_FILL = 0.8      # the ink's larger side (a letter's height) as a fraction of the texture square


def _fit(mask: np.ndarray, tex: int) -> np.ndarray:
  """Crop a large binary mask to its ink, scale it (aspect kept) so its larger side is GLYPH_FILL of the square,
  centre the ink box, and area-downsample (8x) to tex x tex coverage."""
  big = tex * 8
  ys, xs = np.nonzero(mask)
  crop = mask[ys.min():ys.max() + 1, xs.min():xs.max() + 1].astype(np.float32)
  h, w = crop.shape
  scale = GLYPH_FILL * big / max(h, w)
  nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
  crop = cv2.resize(crop, (nw, nh), interpolation=cv2.INTER_LINEAR)
  out = np.zeros((big, big), np.float32)
  y0, x0 = (big - nh) // 2, (big - nw) // 2
  out[y0:y0 + nh, x0:x0 + nw] = crop
  return cv2.resize(out, (tex, tex), interpolation=cv2.INTER_AREA)


def bake_glyph_atlas(tex: int = GLYPH_TEX) -> np.ndarray:
  """Coverage atlas (5, tex, tex) in [0, 1], rows top to bottom: the letters C, O, R, L (OpenCV's Hershey
  duplex font, bold) and a five-pointed star."""
  canvas = 512
  out = []
  for ch in "CORL":
    img = np.zeros((canvas, canvas), np.uint8)
    cv2.putText(img, ch, (canvas // 8, 3 * canvas // 4), cv2.FONT_HERSHEY_DUPLEX, 12.0, 255, 40, cv2.LINE_AA)
    out.append(_fit(img > 127, tex))
  img = np.zeros((canvas, canvas), np.uint8)
  ang = -0.5 * np.pi + np.arange(10) * np.pi / 5
  rad = np.where(np.arange(10) % 2 == 0, 0.45, 0.19) * canvas
  pts = np.stack([0.5 * canvas + rad * np.cos(ang), 0.5 * canvas + rad * np.sin(ang)], -1).round().astype(np.int32)
  cv2.fillPoly(img, [pts], 255, cv2.LINE_AA)
  out.append(_fit(img > 127, tex))
  return np.stack(out).astype(np.float32)


_GLYPHS = bake_glyph_atlas()


def _glyph_coverage(g: jax.Array, lx: jax.Array, ly: jax.Array) -> jax.Array:
  """Bilinear coverage of glyph g at texture-square coordinates (lx, ly) in [-0.5, 0.5], y up; 0 outside."""
  t = _GLYPHS.shape[1]
  col = (lx + 0.5) * t - 0.5
  row = (0.5 - ly) * t - 0.5
  c0, r0 = jnp.floor(col), jnp.floor(row)
  fc, fr = col - c0, row - r0
  flat = jnp.asarray(_GLYPHS.reshape(-1))

  def tap(r, c):
    ok = (r >= 0) & (r < t) & (c >= 0) & (c < t)
    idx = (g * t + jnp.clip(r, 0, t - 1)) * t + jnp.clip(c, 0, t - 1)
    return jnp.where(ok, flat[idx.astype(jnp.int32)], 0.0)

  return ((1 - fr) * ((1 - fc) * tap(r0, c0) + fc * tap(r0, c0 + 1))
          + fr * ((1 - fc) * tap(r0 + 1, c0) + fc * tap(r0 + 1, c0 + 1)))


# ---------------------------------------------------------------------------------------------- materials

def _srgb(r: float, g: float, b: float) -> np.ndarray:
  """A colour picked in sRGB as the renderer's linear albedo (the renderer applies gamma 1/2.2)."""
  return np.array([r, g, b], np.float32) ** 2.2


_ICON_RGB = _srgb(0.95, 0.45, 0.05)


def _local(board: Board, i: int, a: jax.Array, b: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Board coordinates -> target i's frame (rotated), in units of its size."""
  da, db = a - board.centres_k2[i, 0], b - board.centres_k2[i, 1]
  c, s = jnp.cos(board.angle_k[i]), jnp.sin(board.angle_k[i])
  return (c * da + s * db) / board.size_k[i], (-s * da + c * db) / board.size_k[i]


def _ellipse(x, y, cx, cy, rx, ry):
  return ((x - cx) / rx) ** 2 + ((y - cy) / ry) ** 2 < 1.0


def _fruit(kind: int, x: jax.Array, y: jax.Array):
  """Fruit `kind` (0 watermelon slice, 1 apple, 2 pear, 3 banana) in its unit frame: (inside, albedo (3,))."""
  hyp = lambda u, v: jnp.sqrt(u * u + v * v)  # noqa: E731
  green, brown = _srgb(0.2, 0.5, 0.12), _srgb(0.4, 0.25, 0.1)
  if kind == 0:
    d = hyp(x, y - 0.5)
    body = (d < 1.0) & (y < 0.5)
    sdf = jnp.maximum(d - 1.0, y - 0.5)
    seed = jnp.asarray(False)
    for deg in (-35, -65, -90, -115, -145):  # static: five seeds on an arc
      ang = math.radians(deg)
      seed = seed | _ellipse(x, y, 0.55 * math.cos(ang), 0.5 + 0.55 * math.sin(ang), 0.06, 0.1)
    rgb = jnp.where(d > 0.86, green, jnp.where(d > 0.8, _srgb(0.9, 0.93, 0.75), _srgb(0.95, 0.2, 0.25)))
    rgb = jnp.where(seed & (d < 0.78), _srgb(0.08, 0.06, 0.06), rgb)
    gloss = 0.0
  elif kind == 1:
    sdf = jnp.minimum(hyp(x - 0.22, y + 0.05), hyp(x + 0.22, y + 0.05)) - 0.78
    stem = (jnp.abs(x - 0.03) < 0.05) & (y > 0.45) & (y < 0.95)
    leaf = _ellipse(0.87 * (x - 0.28) - 0.5 * (y - 0.82), 0.5 * (x - 0.28) + 0.87 * (y - 0.82), 0, 0, 0.24, 0.1)
    body = (sdf < 0.0) | stem | leaf
    rgb = jnp.where(sdf < 0.0, _srgb(0.8, 0.08, 0.08), jnp.where(stem, brown, green))
    gloss = 1.0
  elif kind == 2:
    da, db = hyp(x, y + 0.32) - 0.64, hyp(x, y - 0.42) - 0.38
    hk = jnp.clip(0.5 + 0.5 * (db - da) / 0.3, 0.0, 1.0)
    sdf = db + (da - db) * hk - 0.3 * hk * (1.0 - hk)  # smooth union of the two discs
    stem = (jnp.abs(x + 0.02) < 0.045) & (y > 0.7) & (y < 1.0)
    body = (sdf < 0.0) | stem
    rgb = jnp.where(sdf < 0.0, _srgb(0.55, 0.75, 0.18), brown)
    gloss = 0.6
  else:
    xs, ys = x / 0.85, y / 0.85
    da, db = hyp(xs, ys - 0.5) - 1.2, hyp(xs, ys - 0.9) - 1.2
    sdf = 0.85 * jnp.maximum(da, -db)
    body = sdf < 0.0
    rgb = jnp.where(jnp.abs(xs) > 1.02, _srgb(0.35, 0.25, 0.1), _srgb(1.0, 0.85, 0.2))
    gloss = 0.3
  # Rounded look: darker towards the outline, a soft highlight up-left on glossy skins.
  shade = 0.62 + 0.38 * _smoothstep(0.0, 0.35, -sdf)
  highlight = gloss * 0.12 * jnp.exp(-((x + 0.3) ** 2 + (y - 0.3) ** 2) / 0.04)
  return body, jnp.where(sdf < 0.0, rgb * shade + highlight, rgb)


def _background(board: Board, a: jax.Array, b: jax.Array, footprint: jax.Array) -> jax.Array:
  """Board material at board coordinates (a, b): paper, wood or grass with earth patches."""
  o = board.tex_offset_3
  lod = lambda freq: 1.0 - _smoothstep(0.3, 1.0, footprint * freq)  # noqa: E731  fade sub-pixel detail
  if board.task == "corl":
    fib, _ = fbm(jnp.stack([a * 900.0, b * 900.0, o[0]]), 2)
    blot, _ = fbm(jnp.stack([a * 60.0, b * 60.0, o[1]]), 2)
    return board.bg_rgb_3 * (0.93 + 0.06 * blot + 0.05 * (fib - 0.5) * lod(900.0))
  if board.task == "fruit":
    warp, _ = fbm(jnp.stack([a * 40.0, b * 160.0, o[0]]), 3)
    grain = 0.5 + 0.5 * jnp.sin(2.0 * math.pi * (b * 260.0 + 4.0 * warp))
    fine, _ = value_noise(jnp.stack([a * 150.0, b * 2500.0, o[1]]))
    dark = board.bg_rgb_3 * jnp.array([0.72, 0.66, 0.6])
    wood = board.bg_rgb_3 + (dark - board.bg_rgb_3) * (0.7 * grain + 0.3 * fine * lod(2500.0))
    return wood
  blades, _ = value_noise(jnp.stack([a * 3000.0, b * 700.0, o[0]]))
  clumps, _ = fbm(jnp.stack([a * 250.0, b * 250.0, o[1]]), 2)
  patches, _ = fbm(jnp.stack([a * 45.0, b * 45.0, o[2]]), 3)
  grass = board.bg_rgb_3 * (0.65 + 0.5 * clumps + 0.45 * (blades - 0.5) * lod(3000.0))
  soil = _srgb(0.45, 0.32, 0.2) * (0.8 + 0.4 * clumps)
  return grass + (soil - grass) * _smoothstep(0.42, 0.32, patches)


def _shade_pixel(board: Board, o_3: jax.Array, d_3: jax.Array, cfg: R.RenderConfig):
  """Linear RGB, target id (-1 = none) and hit distance for one ray."""
  denom = _dot3(d_3, board.normal_3)
  t = _dot3(board.origin_3 - o_3, board.normal_3) / jnp.minimum(denom, -1e-6)
  hit = (denom < -1e-4) & (t > 0.0) & (t < cfg.max_dist)
  t = jnp.where(hit, t, cfg.max_dist)
  rel = o_3 + t * d_3 - board.origin_3
  a, b = _dot3(rel, board.t1_3), _dot3(rel, board.t2_3)
  ndl = jnp.maximum(-denom, 0.0)
  footprint = t / cfg.focal_px / jnp.maximum(ndl, 0.2)
  albedo = _background(board, a, b, footprint)
  target_id = jnp.asarray(-1, jnp.int32)
  gloss = jnp.asarray(0.1, jnp.float32)
  k = board.centres_k2.shape[0]

  if board.task == "corl":
    # The glyph whose centre is nearest (a static loop with a running min), then one bilinear atlas lookup.
    g, dm = jnp.asarray(0, jnp.int32), jnp.asarray(jnp.inf, jnp.float32)
    for i in range(k):
      di = (a - board.centres_k2[i, 0]) ** 2 + (b - board.centres_k2[i, 1]) ** 2
      g, dm = jnp.where(di < dm, i, g), jnp.minimum(di, dm)
    side = board.size_k[g] / GLYPH_FILL
    c, s = jnp.cos(board.angle_k[g]), jnp.sin(board.angle_k[g])
    da, db = a - board.centres_k2[g, 0], b - board.centres_k2[g, 1]
    cover = _glyph_coverage(g, (c * da + s * db) / side, (-s * da + c * db) / side)
    ink = jnp.where(g == k - 1, jnp.asarray(_ICON_RGB), board.ink_rgb_3)
    albedo = albedo + (ink - albedo) * cover
    target_id = jnp.where(cover > 0.5, g, target_id)
  elif board.task == "fruit":
    for i in range(k):
      x, y = _local(board, i, a, b)
      inside, rgb = _fruit(i, x, y)
      albedo = jnp.where(inside, rgb, albedo)
      gloss = jnp.where(inside, 0.0, gloss)  # flat decals: their highlight is painted on (a plane's glint is wide)
      target_id = jnp.where(inside, i, target_id)
  else:
    x, y = _local(board, 0, a, b)
    r, ang = jnp.sqrt(x * x + y * y), jnp.arctan2(y, x)
    r_b = 1.0
    for i in range(board.harm_amp_h.shape[0]):
      r_b = r_b + board.harm_amp_h[i] * jnp.cos((i + 2) * ang + board.harm_phase_h[i])
    rim, _ = value_noise(jnp.stack([3.0 * x / (r + 1e-6), 3.0 * y / (r + 1e-6), 4.0 * r + board.tex_offset_3[2]]))
    soil = _srgb(0.38, 0.27, 0.16) * (0.75 + 0.5 * rim)
    albedo = albedo + (soil - albedo) * _smoothstep(1.55 + 0.3 * rim, 1.05, r / r_b)
    # Inside: dark, darkest at the centre (depth), a sharp edge.
    pit = _srgb(0.06, 0.05, 0.03) * (0.2 + 0.9 * (r / r_b) ** 2)
    inside = r < r_b
    albedo = jnp.where(inside, pit, albedo)
    gloss = jnp.where(inside, 0.0, gloss)  # no glint on the pit: it stays dark under the camera's light
    target_id = jnp.where(inside, 0, target_id)

  irr = board.light_power * (0.05 / jnp.maximum(t, 1e-3)) ** 2
  spec = 0.04 * gloss * irr * (ndl ** 40)
  rgb = albedo * (irr * (0.15 + 0.85 * ndl) + board.room_light) + spec
  # Rays past the board's horizon see the far board, lit by the room only (no black regions a model could take
  # for a target).
  return jnp.where(hit, rgb, board.bg_rgb_3 * board.room_light), jnp.where(hit, target_id, -1), t


def render_board(board: Board, cam_pos_3: jax.Array, cam_rot_33: jax.Array, cfg: R.RenderConfig = R.RenderConfig(),
                 key: jax.Array | None = None) -> R.RenderOut:
  """One tip-camera frame of a board scene with GT boxes of its targets (same conventions as `render.render`)."""
  cam_pos_3 = jnp.asarray(cam_pos_3, jnp.float32)
  shade = jax.vmap(lambda d: _shade_pixel(board, cam_pos_3, d, cfg))
  rgb_n3, ids_n, t_n = shade(R.world_rays(jnp.asarray(cam_rot_33, jnp.float32), cfg))
  return R.finish_frame(rgb_n3, ids_n, t_n, cfg, board.num_targets, jnp.zeros((), jnp.float32), key)


# ------------------------------------------------------------------------------------------------------ env

class GeneralSceneEnv(E.EndoscopeEnv):
  """A sequential general-scene task (module docstring): the endoscope env's robot, dynamics, tracking and
  labels, with a board scene and the hold-k-steps sequence logic."""

  def __init__(self, cfg: GeneralEnvConfig):
    self.cfg = cfg
    self.mj_model, self.model = rb.build_model(cfg.robot)
    self._data0 = mjx.make_data(self.model)
    self.num_targets = len(SEQUENCES[cfg.task])
    self.tip_z = cfg.robot.n_segments * cfg.robot.segment_length
    self._check_board_clearance()

  def _check_board_clearance(self) -> None:
    """Raises if a reachable tip position comes within `board_margin` of the nearest possible board."""
    b = self.cfg.board
    tip = rb.tip_workspace(self.cfg.robot)
    lateral = float(np.max(np.hypot(tip[:, 0], tip[:, 1])))
    nearest = self.tip_z + b.distance[0] - math.tan(math.radians(b.tilt_deg[1])) * lateral
    if float(tip[:, 2].max()) + self.cfg.board_margin >= nearest:
      raise ValueError(f"the tip camera can come within {self.cfg.board_margin * 1e3:.0f} mm of the board: "
                       f"raise BoardConfig.distance {b.distance} or lower tilt_deg {b.tilt_deg}")

  def sample_scene(self, key: jax.Array) -> Board:
    return sample_board(key, self.cfg.task, self.cfg.board, self.tip_z)

  def target_centres(self, scene: Board, time: jax.Array) -> jax.Array:
    return target_centres(scene)

  def render_scene(self, scene: Board, pos_3, rot_33, time, key) -> R.RenderOut:
    return render_board(scene, pos_3, rot_33, self.cfg.render, key)

  def _progress_init(self, proj, front):
    k = self.num_targets
    return jnp.asarray(0, jnp.int32), {"cc_visited": jnp.asarray(0, jnp.int32), "hold": jnp.asarray(0, jnp.int32),
                                       "seq_success": jnp.zeros((k,), bool), "seq_complete": jnp.asarray(False)}

  def _progress_step(self, info: dict[str, Any], boxes, visible, proj, front):
    target = info["target"]
    in_fr = self._track(target, boxes, visible, proj, front)[2] & ~info["seq_complete"]
    hold = jnp.where(in_fr, info["hold"] + 1, 0)
    reached = hold >= self.cfg.hold_steps
    done = info["cc_visited"] + reached.astype(jnp.int32)
    complete = done >= self.num_targets
    progress = {"cc_visited": done, "hold": jnp.where(reached, 0, hold),
                "seq_success": info["seq_success"] | (reached & (jnp.arange(self.num_targets) == target)),
                "seq_complete": complete}
    return jnp.where(reached & ~complete, target + 1, target).astype(jnp.int32), progress, complete

  def _metrics(self, info: dict[str, Any]) -> dict[str, jax.Array]:
    m = super()._metrics(info)
    m["completion"] = info["cc_visited"].astype(jnp.float32) / self.num_targets
    return m


for _task in GENERAL_TASKS:
  E.register_task(_task, GeneralSceneEnv, GeneralEnvConfig(task=_task))


# --------------------------------------------------------------------------------------------- contact sheet

def aim_theta(env: GeneralSceneEnv, point_3: jax.Array) -> jax.Array:
  """Motor angles (2,) that roughly centre a world point (the bending's tangent turns by ~the bending angle; 1.3x
  compensates for the tip's lateral shift), clamped to the motor limits."""
  aim = point_3 - jnp.array([0.0, 0.0, env.tip_z])
  polar = jnp.arctan2(jnp.sqrt(aim[0] ** 2 + aim[1] ** 2), aim[2])
  azimuth = jnp.arctan2(aim[1], aim[0])
  bend = 1.15 * polar
  return rb.clamp_theta(env.cfg.robot, jnp.stack([-bend * jnp.cos(azimuth), bend * jnp.sin(azimuth)]))


def _annotate(rgb_hw3: np.ndarray, boxes_k4: np.ndarray, visible_k: np.ndarray, current: int, text: str):
  img = np.ascontiguousarray(rgb_hw3[..., ::-1])  # BGR for cv2
  h, w = img.shape[:2]
  s = max(1, round(h / 200))
  cv2.circle(img, (w // 2, h // 2), round(labels.fr_radius_px((h, w))), (255, 255, 255), 1, cv2.LINE_AA)
  for i, (b, v) in enumerate(zip(boxes_k4, visible_k)):
    if v:
      x, y, bw, bh = (int(t) for t in b)
      color = (0, 255, 255) if i == current else (0, 255, 0)
      cv2.rectangle(img, (x, y), (x + bw - 1, y + bh - 1), color, s)
      cv2.putText(img, str(i + 1), (x, max(8 * s, y - 2)), cv2.FONT_HERSHEY_SIMPLEX, 0.35 * s, color, max(1, s // 2),
                  cv2.LINE_AA)
  cv2.putText(img, text, (4, h - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.35 * s, (255, 255, 255), max(1, s // 2),
              cv2.LINE_AA)
  return img


def contact_sheet(size: int = 400, per_task: int = 8, seed: int = 0, cols: int = 4,
                  tile: int | None = None) -> np.ndarray:
  """BGR uint8 sheet: one `cols`-wide grid per task, the camera aimed near a random target of a random board;
  drawn: GT boxes (green) with their sequence number, the aimed target (yellow) and its prompt name, the FR."""
  from endovla_jax.sim.contact_sheet import grid, side_by_side
  grids = []
  for t_i, task in enumerate(GENERAL_TASKS):
    env = E.make_env(task, render={"height": size, "width": size})

    @jax.jit
    def frames(keys):
      def one(k):
        board = env.sample_scene(k)
        pick = jax.random.randint(jax.random.fold_in(k, 1), (), 0, env.num_targets)
        jitter = jax.random.uniform(jax.random.fold_in(k, 2), (2,), minval=-0.2, maxval=0.2)
        theta = rb.clamp_theta(env.cfg.robot, aim_theta(env, target_centres(board)[pick]) + jitter)
        pos, rot = rb.equilibrium_pose(env.cfg.robot, theta)
        return render_board(board, pos, rot, env.cfg.render), pick
      return jax.vmap(one)(keys)

    out, picks = jax.device_get(frames(jax.random.split(jax.random.fold_in(jax.random.key(seed), t_i), per_task)))
    names = GENERAL_TARGET_NAMES[task]
    tiles = [_annotate(out.rgb_hw3[i], out.boxes_k4[i], out.visible_k[i], int(picks[i]),
                       f"{task}: {names[int(picks[i])]}") for i in range(per_task)]
    grids.append(grid(tiles, cols, tile))
  return side_by_side(grids)


def main(argv=None):
  from endovla_jax.sim.contact_sheet import sheet_cli
  sheet_cli(contact_sheet, argv, description="Contact sheet of general-scene frames (corl, fruit, hole)",
            out="docs/general_frames.png", per_task=8)


if __name__ == "__main__":
  main()
