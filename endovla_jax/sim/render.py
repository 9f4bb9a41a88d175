"""Pure-JAX tip-camera ray caster with exact ground-truth target boxes.

One camera per call (`render`); vmap (or `render_batch`) over envs. Per pixel: the lumen wall is the far root of
the lumen quadric (the camera is inside it), a PP polyp is a ray-sphere hit in front of the wall, AR patches and CC
markers are decals evaluated at the wall hit point, bubbles are small transparent spheres, fluid is a horizontal
plane. Texture is 3D value noise (with analytic derivatives for bump-mapped normals) in the rest frame of the
tissue; vessels are iso-lines of a second noise field. The light is a point light at the camera: inverse-square
falloff, Lambert diffuse and Blinn-Phong specular (with the light at the eye the half vector is the view vector).

Camera convention (MuJoCo's, so MJX `data.cam_xpos` / `data.cam_xmat.reshape(3, 3)` can be passed directly):
the columns of `cam_rot_33` are the camera's x (image right), y (image up) and z axes in the world; the camera
looks along -z. Pixel (row i, column j) has its centre at (u, v) = (j + 0.5, i + 0.5); v grows downward.
`fovy_deg` is the vertical field of view (MuJoCo's `fovy`).

GT boxes come from the rendered per-pixel target id (the first surface hit, so occlusion is exact; pixels outside
the frame simply do not exist, so clipping is exact): box = [x_min, y_min, x_max - x_min + 1, y_max - y_min + 1] in
pixels with (x, y) the top-left corner; an invisible target gets visible=False and a zero box.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

from endovla_jax.sim import vec3 as v3
from endovla_jax.sim.scene import Scene, deformed, motion_scale_shift, patch_boundary_radius, ray_wall, wall_normal
from endovla_jax.sim.vec3 import V3


SHADERS = ("xla", "pallas")
# Bump when rendered frames change (even by rounding): cached simulator datasets are keyed by it.
RENDER_VERSION = 2


@dataclasses.dataclass(frozen=True)
class RenderConfig:
  height: int = 400
  width: int = 400
  fovy_deg: float = 100.0
  exposure: float = 1.0
  auto_exposure: bool = True  # like an endoscope's AE: scale so the frame's mean luminance hits ae_target
  ae_target: float = 0.5
  light_ref_dist: float = 0.05  # distance (m) at which light_power gives unit irradiance
  ambient: float = 0.12  # wrap/subsurface term: mucosa is translucent, so grazing surfaces are not black
  max_dist: float = 0.4  # rays beyond this (down a tube) are black
  vignette: float = 0.35  # radial darkening strength, 0 = off
  circular_field: bool = False  # black outside the inscribed circle, like many endoscopes (also masks GT)
  noise: bool = True  # master switch for fluid, bubbles and blur sampled in the scene
  sensor_noise: float = 0.01  # Gaussian std on [0, 1] pixel values, only when a key is given
  return_maps: bool = False  # also return per-pixel depth (range, m) and target ids
  # Who runs the per-pixel shader (the same `_shade_pixel` code either way): "xla" vmaps it over pixels and lets
  # XLA fuse it; "pallas" runs it as one Pallas kernel per block of `pallas_block` pixels (Triton on a GPU, with
  # `pallas_warps` warps; the interpreter elsewhere, for tests), so no per-pixel intermediate reaches memory.
  shader: str = "xla"
  pallas_block: int = 256
  pallas_warps: int = 4

  def __post_init__(self):
    if self.shader not in SHADERS:
      raise ValueError(f"RenderConfig.shader={self.shader!r}; expected one of {SHADERS}")
    if self.pallas_block < 16 or self.pallas_block & (self.pallas_block - 1):
      raise ValueError(f"RenderConfig.pallas_block={self.pallas_block}; expected a power of two >= 16")
    if self.height < 8 or self.width < 8:
      raise ValueError(f"RenderConfig: frame {self.height}x{self.width} is too small (>= 8x8 expected)")
    if not 1.0 < self.fovy_deg < 170.0:
      raise ValueError(f"RenderConfig.fovy_deg={self.fovy_deg}; expected a value in (1, 170)")

  @property
  def focal_px(self) -> float:
    return 0.5 * self.height / math.tan(0.5 * math.radians(self.fovy_deg))


class RenderOut(NamedTuple):
  rgb_hw3: jax.Array  # uint8
  boxes_k4: jax.Array  # float32 [x, y, w, h], top-left corner, pixels; zeros where invisible
  visible_k: jax.Array  # bool
  centroids_k2: jax.Array  # float32 (u, v) mean of the target's pixel centres; zeros where invisible
  pixels_k: jax.Array  # int32 number of pixels showing the target
  depth_hw: jax.Array | None = None  # float32 ray length to the first surface (return_maps)
  ids_hw: jax.Array | None = None  # int32 target id per pixel, -1 background (return_maps)


# ----------------------------------------------------------------------------------------------------- noise

def _mix01(h: jax.Array) -> jax.Array:
  """uint32 -> uniform [0, 1) float (lowbias32 finaliser; bit-exact on every backend)."""
  h = (h ^ (h >> 16)) * jnp.uint32(0x7FEB352D)
  h = (h ^ (h >> 15)) * jnp.uint32(0x846CA68B)
  h = h ^ (h >> 16)
  return (h >> 8).astype(jnp.float32) * (1.0 / (1 << 24))


def value_noise(p_3) -> tuple[jax.Array, V3]:
  """Smooth 3D value noise in [0, 1] and its gradient (d/dp), for one point (a (3,) array or a `V3`).

  The 8 lattice hashes are separate scalars (not an (8,) array) so the whole per-pixel computation stays in
  registers instead of materialising a (pixels, 8) hash array.
  """
  p = V3.of(p_3)
  i = p.map(jnp.floor)
  f = p - i
  u = f * f * (3.0 - 2.0 * f)
  du = 6.0 * f * (1.0 - f)
  ii = i.map(lambda c: c.astype(jnp.int32).astype(jnp.uint32))
  hx = [(ii.x + o) * jnp.uint32(0x8DA6B343) for o in (0, 1)]
  hy = [(ii.y + o) * jnp.uint32(0xD8163841) for o in (0, 1)]
  hz = [(ii.z + o) * jnp.uint32(0xCB1AB31F) for o in (0, 1)]
  a, b, c, d, e, f_, g, h = (_mix01(hx[x] ^ hy[y] ^ hz[z]) for z in (0, 1) for y in (0, 1) for x in (0, 1))
  k1, k2, k3 = b - a, c - a, e - a
  k4, k5, k6 = a - b - c + d, a - c - e + g, a - b - e + f_
  k7 = -a + b + c - d + e - f_ - g + h
  ux, uy, uz = u
  val = a + k1 * ux + k2 * uy + k3 * uz + k4 * ux * uy + k5 * uy * uz + k6 * uz * ux + k7 * ux * uy * uz
  grad = du * V3(k1 + k4 * uy + k6 * uz + k7 * uy * uz,
                 k2 + k5 * uz + k4 * ux + k7 * uz * ux,
                 k3 + k6 * ux + k5 * uy + k7 * ux * uy)
  return val, grad


def fbm(p_3, octaves: int, gain: float = 0.5) -> tuple[jax.Array, V3]:
  """Fractal sum of `octaves` value-noise layers, normalised to [0, 1], with its gradient."""
  p = V3.of(p_3)
  val, grad, amp, freq, norm = 0.0, 0.0, 1.0, 1.0, 0.0
  for o in range(octaves):  # static, tiny
    v, g = value_noise(p * freq + 17.31 * o)
    val, grad, norm = val + amp * v, grad + amp * freq * g, norm + amp
    amp, freq = amp * gain, freq * 2.03
  return val / norm, grad / norm


def _smoothstep(e0, e1, x):
  t = jnp.clip((x - e0) / (e1 - e0), 0.0, 1.0)
  return t * t * (3.0 - 2.0 * t)


def _dot3(a, b):
  """Dot product over the last axis of size 3 (or of `V3`s), written out: per-pixel reductions would split
  XLA's fusions."""
  if isinstance(a, V3) or isinstance(b, V3):
    return v3.dot(V3.of(a), V3.of(b))
  return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _normalize(v):
  s = jax.lax.rsqrt(jnp.maximum(_dot3(v, v), 1e-20))
  return v * (s if isinstance(v, V3) else s[..., None])


def _ray_sphere_near(o_3: V3, d_3: V3, c_3: V3, r):
  """Nearest positive hit of a unit ray with a sphere; +inf on a miss (or r == 0)."""
  oc = o_3 - c_3
  b = _dot3(oc, d_3)
  disc = b * b - (_dot3(oc, oc) - r * r)
  t = -b - jnp.sqrt(jnp.maximum(disc, 0.0))
  return jnp.where((disc > 0.0) & (t > 0.0) & (r > 0.0), t, jnp.inf)


# ------------------------------------------------------------------------------------------------- shading

# float32 components: constant arithmetic on them (0.45 * _FLUID_RGB) rounds in float32, as the shader always did.
_SPEC_RGB = V3.of(np.array([1.0, 0.95, 0.9], np.float32))
_MARKER_RGB = V3.of(np.array([0.035, 0.03, 0.035], np.float32))
_FLUID_RGB = V3.of(np.array([0.75, 0.62, 0.35], np.float32))


def _shade_pixel(rest: Scene, geo: Scene, o_3: V3, d_3: V3, cfg: RenderConfig) -> tuple[V3, jax.Array, jax.Array]:
  """Linear RGB, target id (-1 = none) and hit distance for rays from `o_3` along `d_3`.

  Written over `V3` components so the same code shades one pixel under `jax.vmap` (XLA) and a block of pixels
  inside the Pallas kernel, where `rest` / `geo` leaves are scalars read from the kernel's parameter block: the
  shader only reads scene leaves by indexing them (`V3.of(leaf)`, `leaf[i]`) or as scalars.
  """
  task = rest.task
  centre, inv_r2 = V3.of(geo.centre_3), V3.of(geo.inv_r2_3)
  t = jnp.minimum(ray_wall(o_3, d_3, centre, inv_r2), cfg.max_dist)
  if task == "pp":
    polyp_c = V3.of(geo.polyp_centre_3)
    t_p = _ray_sphere_near(o_3, d_3, polyp_c, geo.polyp_radius)
    on_polyp = t_p < t
    t = jnp.minimum(t, t_p)
  p = o_3 + t * d_3
  n = wall_normal(p, centre, inv_r2)
  if task == "pp":
    n = v3.where(on_polyp, _normalize(p - polyp_c), n)

  # Texture lives in the tissue's rest frame so it moves with breathing.
  s, _ = motion_scale_shift(rest)
  p_rest = V3.of(rest.centre_3) + (p - centre) / s
  # Level of detail: fade features finer than ~2 px (the footprint of a pixel at distance t) to avoid aliasing.
  footprint = t / cfg.focal_px / jnp.maximum(jnp.abs(_dot3(n, d_3)), 0.2)
  tex_offset = V3.of(rest.tex_offset_3)
  q = p_rest * rest.tex_freq + tex_offset
  mott, g = fbm(q, 3)
  g = g * (1.0 - _smoothstep(0.08, 0.3, footprint * rest.tex_freq))
  qv = p_rest * rest.vessel_freq + 1.7 * tex_offset
  v_big, _ = fbm(qv, 2)
  v_cap, _ = value_noise(qv * 2.7 + 5.0)
  lod_v = footprint * rest.vessel_freq / rest.vessel_width
  vessel = ((1.0 - _smoothstep(0.0, rest.vessel_width, jnp.abs(v_big - 0.5))) * (1.0 - _smoothstep(1.0, 3.0, lod_v))
            + 0.45 * (1.0 - _smoothstep(0.0, 0.6 * rest.vessel_width, jnp.abs(v_cap - 0.5)))
            * (1.0 - _smoothstep(0.5, 1.2, lod_v)))
  vessel = jnp.minimum(vessel, 1.0) * rest.vessel_strength

  # Haustral folds (colon): periodic tilt of the normal along the axis plus darker valleys.
  fold_phase = 2.0 * math.pi * p_rest.z / rest.fold_period
  off_polyp = jnp.where(on_polyp, 0.0, 1.0) if task == "pp" else 1.0
  fold = (rest.fold_strength * off_polyp
          * (1.0 - _smoothstep(0.08, 0.25, footprint / rest.fold_period)))
  n = n + V3(0.0, 0.0, 1.0) * fold * jnp.cos(fold_phase)

  mucosa = V3.of(rest.mucosa_rgb_3)
  base = mucosa * (0.8 + 0.4 * mott) * (1.0 - 0.25 * fold * (0.5 + 0.5 * jnp.sin(fold_phase)))
  vessel_rgb = mucosa * V3(0.6, 0.22, 0.3)
  albedo = base + (vessel_rgb - base) * vessel
  bump, shine, spec_gain = rest.bump_strength, rest.shininess, 1.0

  target_id = jnp.asarray(-1, jnp.int32)
  if task == "pp":
    # Polyp: paler/orange, finer mottling (pit pattern), faint vessels, glossier.
    polyp_rgb = V3.of(rest.polyp_rgb_3) * (0.85 + 0.3 * mott) * (1.0 - 0.25 * vessel)
    albedo = v3.where(on_polyp, polyp_rgb, albedo)
    shine = jnp.where(on_polyp, 1.3 * shine, shine)
    spec_gain = jnp.where(on_polyp, 1.4, spec_gain)
    target_id = jnp.where(on_polyp, 0, -1)
  if task in ("ar", "cc"):
    rel = p - V3.of(geo.patch_centre_3)
    t1 = V3.of(geo.patch_t1_3)
    t2 = v3.cross(V3.of(geo.patch_normal_3), t1)
    angle = jnp.arctan2(_dot3(rel, t2), _dot3(rel, t1))
    r_b = patch_boundary_radius(geo, angle)
    dist = jnp.sqrt(_dot3(rel, rel))
    in_patch = dist < r_b
    # Mottled interior, loss of the vascular pattern, feathered colour edge (mask stays the exact boundary).
    w_patch = _smoothstep(r_b, 0.75 * r_b, dist) * (0.75 + 0.25 * mott)
    patch_rgb = V3.of(rest.patch_rgb_3) * (0.75 + 0.5 * mott)
    albedo = albedo + (patch_rgb - albedo) * w_patch
    bump = bump * (1.0 - 0.5 * w_patch)
    if task == "ar":
      target_id = jnp.where(in_patch, 0, target_id)
  if task == "cc":
    # Nearest marker by a static loop with a running min (argmin/gather would split the per-pixel fusion).
    k, dm = jnp.asarray(0, jnp.int32), jnp.asarray(jnp.inf, jnp.float32)
    for i in range(geo.marker_centres_k3.shape[0]):
      rel_m = V3.of(geo.marker_centres_k3[i]) - p
      di = _dot3(rel_m, rel_m)
      k, dm = jnp.where(di < dm, i, k), jnp.minimum(di, dm)
    dm = jnp.sqrt(dm)
    in_marker = dm < geo.marker_radius
    w_marker = _smoothstep(geo.marker_radius, 0.85 * geo.marker_radius, dm)
    albedo = albedo + (_MARKER_RGB * (0.8 + 0.4 * mott) - albedo) * w_marker
    bump = bump * (1.0 - 0.7 * w_marker)
    spec_gain = spec_gain * (1.0 - 0.7 * w_marker)  # matte ink: keep the markers black under the light
    target_id = jnp.where(in_marker, k, target_id)

  # Bump-mapped normal: remove the gradient's normal component, tilt against it.
  g_t = g - _dot3(g, n) * n
  n = _normalize(n - bump * g_t)
  light = -d_3  # the light is at the eye, so L = V = H
  ndl = jnp.maximum(_dot3(n, light), 0.0)
  irr = rest.light_power * (cfg.light_ref_dist / jnp.maximum(t, 1e-3)) ** 2
  spec = rest.spec_strength * spec_gain * (ndl**shine + 0.8 * ndl ** (6.0 * shine))
  rgb = irr * (albedo * (cfg.ambient + (1.0 - cfg.ambient) * ndl) + spec * _SPEC_RGB)

  if cfg.noise:
    # Fluid pool: a horizontal plane below fluid_y; tinted, with glints from rippled normals.
    t_f = (geo.fluid_y - o_3.y) / jnp.minimum(d_3.y, -1e-12)
    in_fluid = geo.fluid_on & (o_3.y > geo.fluid_y) & (t_f > 0.0) & (t_f < t)
    n_f = _normalize(V3(0.0, 1.0, 0.0) - 0.25 * g_t)
    ndl_f = jnp.maximum(_dot3(n_f, light), 0.0)
    irr_f = rest.light_power * (cfg.light_ref_dist / jnp.maximum(t_f, 1e-3)) ** 2
    fluid_rgb = rgb * (0.55 + 0.45 * _FLUID_RGB) + irr_f * (0.04 * _FLUID_RGB + 0.8 * ndl_f**30 * _SPEC_RGB)
    rgb = v3.where(in_fluid, fluid_rgb, rgb)
    t_near = jnp.where(in_fluid, t_f, t)
    # Bubbles: transparent spheres with a bright rim and a sharp glint; they do not hide targets.
    zero = jnp.zeros((), jnp.float32)
    t_b, c_b = jnp.asarray(jnp.inf, jnp.float32), V3(zero, zero, zero)
    for i in range(geo.bubble_radii_b.shape[0]):
      c_i = V3.of(geo.bubble_centres_b3[i])
      ti = _ray_sphere_near(o_3, d_3, c_i, geo.bubble_radii_b[i])
      c_b = v3.where(ti < t_b, c_i, c_b)
      t_b = jnp.minimum(ti, t_b)
    hit_b = t_b < t_near
    t_bj = jnp.minimum(t_b, cfg.max_dist)  # finite even on a miss, so the unused branch has no NaN
    n_b = _normalize(o_3 + t_bj * d_3 - c_b)
    ndl_b = jnp.clip(_dot3(n_b, light), 0.0, 1.0)
    rim = (1.0 - ndl_b) ** 3
    irr_b = rest.light_power * (cfg.light_ref_dist / jnp.maximum(t_bj, 1e-3)) ** 2
    bubble_rgb = rgb * (1.0 - 0.4 * rim) + irr_b * (0.5 * rim + 3.0 * ndl_b**200) * _SPEC_RGB
    rgb = v3.where(hit_b, bubble_rgb, rgb)
  return rgb, target_id, t


# -------------------------------------------------------------------------------------------------- camera

def _pixel_rays_cam(cfg: RenderConfig) -> np.ndarray:
  """Unit ray directions in the camera frame for every pixel centre, (H*W, 3), row-major."""
  f = cfg.focal_px
  v, u = np.meshgrid(np.arange(cfg.height) + 0.5, np.arange(cfg.width) + 0.5, indexing="ij")
  d = np.stack([(u - 0.5 * cfg.width) / f, -(v - 0.5 * cfg.height) / f, -np.ones_like(u)], axis=-1)
  d /= np.linalg.norm(d, axis=-1, keepdims=True)
  return d.reshape(-1, 3).astype(np.float32)


def project_point(p_world_3: jax.Array, cam_pos_3: jax.Array, cam_rot_33: jax.Array,
                  cfg: RenderConfig) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Pinhole projection of world points (..., 3) -> (u, v) pixel coordinates and whether they are in front."""
  p_cam = (p_world_3 - cam_pos_3) @ cam_rot_33  # rows: coordinates in the camera frame
  depth = -p_cam[..., 2]
  inv = cfg.focal_px / jnp.where(depth > 1e-9, depth, 1e-9)
  u = 0.5 * cfg.width + p_cam[..., 0] * inv
  v = 0.5 * cfg.height - p_cam[..., 1] * inv
  return u, v, depth > 1e-9


# ------------------------------------------------------------------------------------------------- frames

def _blur(img_hw3: jax.Array, sigma: jax.Array) -> jax.Array:
  """Separable 5-tap Gaussian (sigma in px; ~0 leaves the image unchanged)."""
  taps = jnp.arange(-2, 3, dtype=jnp.float32)
  w = jnp.exp(-0.5 * (taps / jnp.maximum(sigma, 1e-3)) ** 2)
  w = w / jnp.sum(w)
  for axis in (0, 1):
    pad = [(2, 2) if a == axis else (0, 0) for a in range(3)]
    x = jnp.pad(img_hw3, pad, mode="edge")
    n = img_hw3.shape[axis]
    img_hw3 = sum(w[i] * jax.lax.slice_in_dim(x, i, i + n, axis=axis) for i in range(5))
  return img_hw3


def boxes_from_ids(ids_hw: jax.Array, k: int):
  """Exact boxes of targets 0..k-1 from a per-pixel id map: (boxes_k4, visible_k, centroids_k2, pixels_k)."""
  h, w = ids_hw.shape
  hit_khw = ids_hw[None] == jnp.arange(k, dtype=ids_hw.dtype)[:, None, None]
  cols_kw, rows_kh = jnp.any(hit_khw, axis=1), jnp.any(hit_khw, axis=2)
  visible = jnp.any(cols_kw, axis=1)
  x0 = jnp.argmax(cols_kw, axis=1)
  x1 = w - 1 - jnp.argmax(cols_kw[:, ::-1], axis=1)
  y0 = jnp.argmax(rows_kh, axis=1)
  y1 = h - 1 - jnp.argmax(rows_kh[:, ::-1], axis=1)
  boxes = jnp.stack([x0, y0, x1 - x0 + 1, y1 - y0 + 1], axis=-1).astype(jnp.float32)
  boxes = jnp.where(visible[:, None], boxes, 0.0)
  n_k = jnp.sum(hit_khw, axis=(1, 2), dtype=jnp.int32)
  u_sum = jnp.sum(jnp.sum(hit_khw, axis=1, dtype=jnp.float32) * (jnp.arange(w) + 0.5), axis=1)
  v_sum = jnp.sum(jnp.sum(hit_khw, axis=2, dtype=jnp.float32) * (jnp.arange(h) + 0.5), axis=1)
  cent = jnp.stack([u_sum, v_sum], axis=-1) / jnp.maximum(n_k, 1)[:, None].astype(jnp.float32)
  return boxes, visible, cent, n_k


def render(scene: Scene, cam_pos_3: jax.Array, cam_rot_33: jax.Array, cfg: RenderConfig = RenderConfig(),
           key: jax.Array | None = None) -> RenderOut:
  """Render one tip-camera frame of `scene` (at `scene.time`) with GT boxes of its K targets.

  `key` only drives sensor noise; without it the frame is a deterministic function of (scene, pose).
  """
  geo = deformed(scene)
  cam_pos_3 = jnp.asarray(cam_pos_3, jnp.float32)
  cam_rot_33 = jnp.asarray(cam_rot_33, jnp.float32)
  rgb_n3, ids_n, t_n = shade_rays(scene, geo, cam_pos_3, world_rays(cam_rot_33, cfg), cfg)
  return finish_frame(rgb_n3, ids_n, t_n, cfg, scene.num_targets, scene.blur_px, key)


def shade_rays(scene: Scene, geo: Scene, cam_pos_3: jax.Array, rays_n3: jax.Array,
               cfg: RenderConfig) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Linear RGB (N, 3), target ids (N,) and hit distances (N,) of N rays from the camera, by `cfg.shader`."""
  if cfg.shader == "pallas":
    return _shade_rays_pallas(scene, geo, cam_pos_3, rays_n3, cfg)
  shade = jax.vmap(lambda d: _shade_pixel(scene, geo, V3.of(cam_pos_3), V3.of(d), cfg))
  rgb, ids_n, t_n = shade(rays_n3)
  return rgb.stack(-1), ids_n, t_n


class _ParamLeaf:
  """A non-scalar scene leaf inside the Pallas kernel: indexing it down to a scalar loads that scalar from the
  kernel's parameter block (Triton has no 3- or 8-element vectors); partial indexing gives a smaller leaf."""

  def __init__(self, ref, offset: int, shape: tuple[int, ...], dtype):
    self.ref, self.offset, self.shape, self.dtype = ref, offset, shape, dtype

  def __getitem__(self, idx):
    idx = tuple(i for i in (idx if isinstance(idx, tuple) else (idx,)) if i is not Ellipsis)
    if len(idx) > len(self.shape) or not all(isinstance(i, int) and 0 <= i < n for i, n in zip(idx, self.shape)):
      raise IndexError(f"kernel parameter of shape {self.shape}: static in-range integer indices expected, got {idx}")
    rest = self.shape[len(idx):]
    offset = self.offset + int(np.ravel_multi_index(idx + (0,) * len(rest), self.shape)) if idx else self.offset
    if rest:
      return _ParamLeaf(self.ref, offset, rest, self.dtype)
    return _load_param(self.ref, offset, self.dtype)


def _load_param(ref, offset: int, dtype):
  v = ref[offset]
  if dtype == jnp.bool_:
    return v != 0.0
  return v if jnp.issubdtype(dtype, jnp.floating) else v.astype(dtype)


def _pack_params(tree) -> tuple[jax.Array, object]:
  """Every leaf of `tree` as float32 in one flat (P,) vector (P a power of two: a Triton block), and the
  function that rebuilds `tree` from the kernel's reference to it (scalars loaded, arrays as `_ParamLeaf`s)."""
  leaves, treedef = jax.tree.flatten(tree)
  leaves = [jnp.asarray(x) for x in leaves]
  flat = jnp.concatenate([x.ravel().astype(jnp.float32) for x in leaves])
  size = max(16, 1 << max(int(flat.shape[0]) - 1, 0).bit_length())
  flat = jnp.pad(flat, (0, size - flat.shape[0]))
  layout, offset = [], 0
  for x in leaves:
    layout.append((offset, x.shape, x.dtype))
    offset += x.size

  def unpack(ref):
    return jax.tree.unflatten(treedef, [_load_param(ref, o, dt) if not shape else _ParamLeaf(ref, o, shape, dt)
                                        for o, shape, dt in layout])
  return flat, unpack


def _shade_rays_pallas(scene: Scene, geo: Scene, cam_pos_3: jax.Array, rays_n3: jax.Array,
                       cfg: RenderConfig) -> tuple[jax.Array, jax.Array, jax.Array]:
  """`shade_rays` as one Pallas program per `pallas_block` rays (padded to a whole number of blocks); under vmap
  over envs Pallas adds the env axis to the grid."""
  n = rays_n3.shape[0]
  block = cfg.pallas_block
  n_pad = -(-n // block) * block
  rays = jnp.pad(rays_n3, ((0, n_pad - n), (0, 0)), mode="edge")
  params, unpack = _pack_params((scene, geo, cam_pos_3))

  def kernel(params_ref, dx_ref, dy_ref, dz_ref, r_ref, g_ref, b_ref, id_ref, t_ref):
    rest, geo_k, o = unpack(params_ref)
    rgb, ids, t = _shade_pixel(rest, geo_k, V3.of(o), V3(dx_ref[...], dy_ref[...], dz_ref[...]), cfg)
    for ref, val in zip((r_ref, g_ref, b_ref, id_ref, t_ref), (*rgb, ids, t)):
      ref[...] = jnp.broadcast_to(val, (block,)).astype(ref.dtype)

  pix = pl.BlockSpec((block,), lambda i: (i,))
  f32 = jax.ShapeDtypeStruct((n_pad,), jnp.float32)
  call = functools.partial(
      pl.pallas_call, kernel, grid=(n_pad // block,),
      in_specs=[pl.BlockSpec(params.shape, lambda i: (0,)), pix, pix, pix], out_specs=(pix,) * 5,
      out_shape=(f32, f32, f32, jax.ShapeDtypeStruct((n_pad,), jnp.int32), f32), name="endoscope_shader")

  def triton(*args):
    return call(compiler_params=pl_triton.CompilerParams(num_warps=cfg.pallas_warps, num_stages=1))(*args)

  # Chosen when lowering, so exporting for "cuda" on a CPU-only machine lowers (and so checks) the Triton kernel.
  r, g, b, ids, t = jax.lax.platform_dependent(params, rays[:, 0], rays[:, 1], rays[:, 2], cuda=triton,
                                               default=lambda *args: call(interpret=True)(*args))
  return jnp.stack([r[:n], g[:n], b[:n]], axis=-1), ids[:n], t[:n]


def world_rays(cam_rot_33: jax.Array, cfg: RenderConfig) -> jax.Array:
  """Unit ray directions in the world of every pixel centre, (H*W, 3), row-major."""
  d_cam = _pixel_rays_cam(cfg)
  return sum(jnp.asarray(d_cam[:, i:i + 1]) * cam_rot_33[:, i] for i in range(3))  # R @ d, written out


def finish_frame(rgb_n3: jax.Array, ids_n: jax.Array, t_n: jax.Array, cfg: RenderConfig, num_targets: int,
                 blur_px: jax.Array, key: jax.Array | None) -> RenderOut:
  """Shaded linear RGB (H*W, 3), target ids and hit distances per pixel -> the camera's frame and GT boxes:
  auto exposure, tone curve, gamma, vignette, defocus blur (`blur_px`, with `cfg.noise`), sensor noise (with a
  key), circular field mask. Shared by every scene type's renderer."""
  hw = (cfg.height, cfg.width)
  rgb = rgb_n3.reshape(hw + (3,))
  ids = ids_n.reshape(hw)
  exposure = cfg.exposure
  if cfg.auto_exposure:
    lum = jnp.mean(0.3 * rgb[..., 0] + 0.6 * rgb[..., 1] + 0.1 * rgb[..., 2])  # written out: no GEMM
    exposure = exposure * jnp.clip(cfg.ae_target / jnp.maximum(lum, 1e-6), 0.05, 20.0)
  x = exposure * rgb
  img = x * (1.0 + x / 6.0) / (1.0 + x)  # extended Reinhard (white point ~2.4): a long shoulder for near walls
  img = jnp.minimum(img, 1.0)
  img = img ** (1.0 / 2.2)
  yy, xx = np.meshgrid(np.arange(cfg.height) + 0.5, np.arange(cfg.width) + 0.5, indexing="ij")
  r2 = ((xx - 0.5 * cfg.width) ** 2 + (yy - 0.5 * cfg.height) ** 2) / (0.25 * min(hw) ** 2)
  if cfg.vignette > 0:
    img = img * jnp.asarray(1.0 - cfg.vignette * np.clip(r2 / 2.0, 0.0, 1.0) ** 1.5, jnp.float32)[..., None]
  if cfg.noise:
    img = _blur(img, blur_px)
  if key is not None and cfg.sensor_noise > 0:
    img = img + cfg.sensor_noise * jax.random.normal(key, img.shape, jnp.float32)
  if cfg.circular_field:
    inside = jnp.asarray(r2 <= 1.0)
    img = img * inside[..., None]
    ids = jnp.where(inside, ids, -1)
  rgb_u8 = jnp.clip(jnp.round(img * 255.0), 0, 255).astype(jnp.uint8)

  boxes, visible, cent, n_k = boxes_from_ids(ids, num_targets)
  maps = (t_n.reshape(hw), ids) if cfg.return_maps else (None, None)
  return RenderOut(rgb_u8, boxes, visible, cent, n_k, *maps)


def render_batch(scenes: Scene, cam_pos_n3: jax.Array, cam_rot_n33: jax.Array, cfg: RenderConfig = RenderConfig(),
                 keys_n: jax.Array | None = None, chunk: int | None = None) -> RenderOut:
  """`render` over a batch of envs; `chunk` bounds memory by rendering that many envs at a time (lax.map)."""
  if keys_n is None:
    fn = lambda args: render(args[0], args[1], args[2], cfg)  # noqa: E731
    xs = (scenes, cam_pos_n3, cam_rot_n33)
  else:
    fn = lambda args: render(args[0], args[1], args[2], cfg, args[3])  # noqa: E731
    xs = (scenes, cam_pos_n3, cam_rot_n33, keys_n)
  if chunk is None:
    return jax.vmap(fn)(xs)
  return jax.lax.map(fn, xs, batch_size=chunk)
