"""Procedural endoscopy scenes: an analytic lumen with per-env randomised mucosa, lighting and targets.

World frame (metres), shared by the robot, the renderer and the oracle:
  * The endoscope's bending section starts at the origin and points along +z; the straight tip sits at about
    (0, 0, `SceneConfig.anchor_z`). Bending moves the tip camera by a few cm around there.
  * +y is "up" (the straight camera's image up, and the direction opposite to gravity for fluid pools); the
    straight camera looks along +z with MuJoCo's camera axes x_cam = world -x (image right), y_cam = world +y.
  * The lumen is a quadric around `Scene.centre_3`: a stomach-like ellipsoid that encloses the origin (back wall
    `stomach_back` behind it, far wall ahead), or a colon-like elliptic tube along z (`inv_r2_3[2] == 0`).
  * Targets lie on the wall ahead of the tip: their centre is the wall point hit by a ray from the anchor at a
    polar angle in `target_polar_deg` (`colon_target_polar_deg` for the tube) from +z, random azimuth, so a
    straight camera sees them off-centre and bending can centre them.
Tasks: 'pp' a polyp (sphere partly sunk into the wall), 'ar' an abnormal region (irregular discoloured decal),
'cc' a ring of `n_markers` dark circular markers (decals) around a small lesion.
A `Scene` holds the rest geometry plus `time`; `scene_at_time` only sets the time and the deformed geometry
(breathing: a periodic scale about the lumen centre plus a small vertical shift) is computed by `deformed` /
`target_centres`, so it never compounds.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

from endovla_jax.sim.vec3 import V3

TASKS = ("pp", "ar", "cc")
LUMENS = ("stomach", "colon")


@dataclasses.dataclass(frozen=True)
class SceneConfig:
  """Ranges `(lo, hi)` are sampled uniformly per env."""
  lumen: str = "stomach"
  stomach_radii_lo: tuple[float, float, float] = (0.030, 0.028, 0.040)
  stomach_radii_hi: tuple[float, float, float] = (0.042, 0.038, 0.055)
  stomach_back: tuple[float, float] = (0.015, 0.025)  # distance from the origin to the back wall (-z)
  colon_radius: tuple[float, float] = (0.018, 0.026)
  colon_ellipticity: tuple[float, float] = (0.85, 1.0)  # ry / rx
  colon_fold_period: tuple[float, float] = (0.012, 0.02)  # haustral folds along z
  colon_fold_strength: tuple[float, float] = (0.25, 0.5)
  anchor_z: float = 0.02
  target_polar_deg: tuple[float, float] = (12.0, 38.0)  # stomach; a tube needs oblique rays to reach the wall
  colon_target_polar_deg: tuple[float, float] = (28.0, 50.0)
  # Mucosa texture (frequencies in 1/m) and vessels.
  tex_freq: tuple[float, float] = (180.0, 320.0)
  vessel_freq: tuple[float, float] = (70.0, 130.0)
  vessel_width: tuple[float, float] = (0.025, 0.05)  # iso-band half width in noise units
  vessel_strength: tuple[float, float] = (0.45, 0.85)
  bump_strength: tuple[float, float] = (0.1, 0.3)
  light_power: tuple[float, float] = (0.75, 1.3)
  spec_strength: tuple[float, float] = (0.25, 0.8)
  shininess: tuple[float, float] = (10.0, 30.0)
  # PP: sphere radius and how far its centre sits inside the lumen (fraction of the radius; 0 = hemisphere).
  polyp_radius: tuple[float, float] = (0.005, 0.010)
  polyp_lift: tuple[float, float] = (0.0, 0.6)
  # AR: mean radius, boundary irregularity (relative amplitude of angular harmonics 2..n_harmonics+1).
  patch_radius: tuple[float, float] = (0.008, 0.015)
  patch_irregularity: tuple[float, float] = (0.15, 0.35)
  patch_harmonics: int = 4
  # CC: ring of markers around a lesion.
  n_markers: int = 8
  ring_radius: tuple[float, float] = (0.015, 0.024)
  marker_radius: tuple[float, float] = (0.003, 0.0042)
  lesion_radius: tuple[float, float] = (0.003, 0.005)
  cc_polar_deg: tuple[float, float] = (0.0, 12.0)  # ring centre's polar angle from the anchor (stomach)
  colon_cc_polar_deg: tuple[float, float] = (32.0, 45.0)
  colon_ring_scale: float = 0.6  # rings and markers shrink in the narrower colon
  # Nuisances: fluid pool, bubbles (static count, each present with bubble_prob), defocus blur.
  fluid_prob: float = 0.2
  n_bubbles: int = 4
  bubble_prob: float = 0.3
  bubble_radius: tuple[float, float] = (0.0008, 0.0025)
  blur_prob: float = 0.2
  blur_px: tuple[float, float] = (0.6, 1.6)
  # Tissue motion (breathing); amplitude 0 disables.
  motion_amp: float = 0.0  # relative scale amplitude
  motion_shift: float = 0.0  # vertical shift amplitude, metres
  motion_freq_hz: tuple[float, float] = (0.2, 0.33)

  def __post_init__(self):
    if self.lumen not in LUMENS:
      raise ValueError(f"SceneConfig.lumen={self.lumen!r}; expected one of {LUMENS}")
    if self.n_markers < 3:
      raise ValueError(f"SceneConfig.n_markers={self.n_markers}; CC needs at least 3 markers")


@struct.dataclass
class Scene:
  """One env's scene (a pytree; vmap `sample_scene` over keys for a batch). Rest geometry, world frame."""
  task: str = struct.field(pytree_node=False)
  centre_3: jax.Array
  inv_r2_3: jax.Array  # quadric weights 1/r^2 per axis; z weight 0 for a tube
  fold_period: jax.Array
  fold_strength: jax.Array
  # material and light
  tex_offset_3: jax.Array
  tex_freq: jax.Array
  vessel_freq: jax.Array
  vessel_width: jax.Array
  vessel_strength: jax.Array
  bump_strength: jax.Array
  mucosa_rgb_3: jax.Array
  light_power: jax.Array
  spec_strength: jax.Array
  shininess: jax.Array
  # PP
  polyp_centre_3: jax.Array
  polyp_radius: jax.Array
  polyp_rgb_3: jax.Array
  # AR patch (also the CC lesion)
  patch_centre_3: jax.Array
  patch_normal_3: jax.Array  # inward wall normal at the patch centre
  patch_t1_3: jax.Array  # tangent frame (t1, t2 = n x t1) for the boundary angle
  patch_radius: jax.Array
  patch_harm_amp_h: jax.Array
  patch_harm_phase_h: jax.Array
  patch_rgb_3: jax.Array
  # CC markers
  marker_centres_k3: jax.Array
  marker_radius: jax.Array
  # nuisances
  fluid_on: jax.Array  # bool
  fluid_y: jax.Array
  bubble_centres_b3: jax.Array
  bubble_radii_b: jax.Array  # 0 = absent
  blur_px: jax.Array  # 0 = sharp
  # tissue motion
  time: jax.Array
  motion_amp: jax.Array
  motion_shift: jax.Array
  motion_freq: jax.Array
  motion_phase: jax.Array

  @property
  def num_targets(self) -> int:
    return num_targets(self.task, self.marker_centres_k3.shape[-2])


def num_targets(task: str, n_markers: int) -> int:
  """Static K: the number of boxes the renderer returns for a task."""
  if task not in TASKS:
    raise ValueError(f"unknown task {task!r}; expected one of {TASKS}")
  return n_markers if task == "cc" else 1


def _sum3(v: jax.Array) -> jax.Array:
  """Sum over a last axis of size 3, written out (the renderer calls this per pixel; a reduce op there would
  split XLA's fusion). Also takes a `V3` (the renderer's structure-of-arrays vectors)."""
  if isinstance(v, V3):
    return v.x + v.y + v.z
  return v[..., 0] + v[..., 1] + v[..., 2]


def _normalize(v: jax.Array) -> jax.Array:
  norm = jnp.sqrt(jnp.maximum(_sum3(v * v), 1e-20))
  return v / (norm if isinstance(v, V3) else norm[..., None])


def ray_wall(o_3: jax.Array, d_3: jax.Array, centre_3: jax.Array, inv_r2_3: jax.Array) -> jax.Array:
  """Distance along unit ray d from o (inside the quadric) to the wall: the far root of the quadric.

  Uses t = -2C / (B + sqrt(B^2 - 4AC)), which stays finite as A -> 0 (rays along a tube's axis give a huge t
  that the renderer fades to black).
  """
  oc = o_3 - centre_3
  a = _sum3(inv_r2_3 * d_3 * d_3)
  b = 2.0 * _sum3(inv_r2_3 * d_3 * oc)
  c = _sum3(inv_r2_3 * oc * oc) - 1.0
  disc = jnp.maximum(b * b - 4.0 * a * c, 0.0)
  # A camera outside the lumen (c > 0) gets t clamped to 0 rather than a NaN.
  return jnp.maximum(-2.0 * c / jnp.maximum(b + jnp.sqrt(disc), 1e-12), 0.0)


def wall_normal(p_3: jax.Array, centre_3: jax.Array, inv_r2_3: jax.Array) -> jax.Array:
  """Unit wall normal at p pointing into the lumen."""
  return -_normalize(inv_r2_3 * (p_3 - centre_3))


def motion_scale_shift(scene: Scene) -> tuple[jax.Array, jax.Array]:
  """Breathing at `scene.time`: (scale about the lumen centre, vertical shift in metres)."""
  phase = 2.0 * math.pi * scene.motion_freq * scene.time + scene.motion_phase
  return 1.0 + scene.motion_amp * jnp.sin(phase), scene.motion_shift * jnp.sin(phase)


def deform_points(scene: Scene, p_n3: jax.Array) -> jax.Array:
  """Rest-frame points -> world points at `scene.time`."""
  s, dy = motion_scale_shift(scene)
  return scene.centre_3 + s * (p_n3 - scene.centre_3) + jnp.array([0.0, 1.0, 0.0]) * dy


def deformed(scene: Scene) -> Scene:
  """The scene's geometry at `scene.time` (rest geometry when motion is off); texture coordinates stay in the
  rest frame (the renderer maps hit points back with `motion_scale_shift`)."""
  s, dy = motion_scale_shift(scene)
  up = jnp.array([0.0, 1.0, 0.0])
  return scene.replace(
      centre_3=scene.centre_3 + up * dy,
      inv_r2_3=scene.inv_r2_3 / (s * s),
      polyp_centre_3=deform_points(scene, scene.polyp_centre_3),
      polyp_radius=scene.polyp_radius * s,
      patch_centre_3=deform_points(scene, scene.patch_centre_3),
      patch_radius=scene.patch_radius * s,
      marker_centres_k3=deform_points(scene, scene.marker_centres_k3),
      marker_radius=scene.marker_radius * s,
      bubble_centres_b3=deform_points(scene, scene.bubble_centres_b3),
      bubble_radii_b=scene.bubble_radii_b * s,
      fluid_y=scene.fluid_y + dy,
  )


def scene_at_time(scene: Scene, t_seconds: jax.Array | float) -> Scene:
  """The same scene at time t (tissue motion is applied by the renderer / `target_centres`)."""
  return scene.replace(time=jnp.asarray(t_seconds, jnp.float32))


def target_centres(scene: Scene) -> jax.Array:
  """World-frame centres of the K targets at `scene.time`, shape (K, 3): PP the polyp sphere's centre, AR the
  patch centre, CC the marker centres (for the oracle: `render.project_point` maps them to pixels)."""
  geo = deformed(scene)
  if scene.task == "pp":
    return geo.polyp_centre_3[None]
  if scene.task == "ar":
    return geo.patch_centre_3[None]
  return geo.marker_centres_k3


class Draws:
  """Uniforms from ONE PRNG call, consumed in order: far cheaper to compile than dozens of split/uniform ops."""

  def __init__(self, key: jax.Array, n: int):
    self._u = jax.random.uniform(key, (n,), jnp.float32)
    self._i = 0

  def _take(self, shape) -> jax.Array:
    size = math.prod(shape)
    if self._i + size > self._u.shape[0]:
      raise RuntimeError("scene.py: Draws buffer too small; raise the size its caller (sample_scene, ...) asks for")
    out = self._u[self._i:self._i + size].reshape(shape)
    self._i += size
    return out

  def uniform(self, lohi, shape=()) -> jax.Array:
    lo, hi = (jnp.asarray(v, jnp.float32) for v in lohi)
    return lo + (hi - lo) * self._take(tuple(shape) + lo.shape)

  def bernoulli(self, p: float, shape=()) -> jax.Array:
    return self._take(tuple(shape)) < p

  def dirichlet_ones(self, n: int) -> jax.Array:
    e = -jnp.log(jnp.maximum(self._take((n,)), 1e-12))  # Exp(1) draws, normalised -> Dirichlet(1, ..., 1)
    return e / jnp.sum(e)


def _direction(polar: jax.Array, azimuth: jax.Array) -> jax.Array:
  s = jnp.sin(polar)
  return jnp.stack([s * jnp.cos(azimuth), s * jnp.sin(azimuth), jnp.cos(polar)], axis=-1)


def _tangent_frame(n_3: jax.Array) -> tuple[jax.Array, jax.Array]:
  helper = jnp.where(jnp.abs(n_3[1]) < 0.9, jnp.array([0.0, 1.0, 0.0]), jnp.array([1.0, 0.0, 0.0]))
  t1 = _normalize(jnp.cross(helper, n_3))
  return t1, jnp.cross(n_3, t1)


def sample_scene(key: jax.Array, task: str, cfg: SceneConfig = SceneConfig()) -> Scene:
  """A random scene for `task` in {'pp', 'ar', 'cc'} (pure; vmap over keys for a batch)."""
  if task not in TASKS:
    raise ValueError(f"unknown task {task!r}; expected one of {TASKS}")
  dr = Draws(key, 64 + 3 * cfg.patch_harmonics + 2 * cfg.n_markers + 4 * cfg.n_bubbles)
  f32 = jnp.float32

  if cfg.lumen == "stomach":
    radii = dr.uniform((cfg.stomach_radii_lo, cfg.stomach_radii_hi))
    back = dr.uniform(cfg.stomach_back)
    centre = jnp.array([0.0, 0.0, 0.0], f32).at[2].set(radii[2] - back)
    inv_r2 = 1.0 / radii**2
    fold_period, fold_strength = jnp.asarray(1.0, f32), jnp.asarray(0.0, f32)
  else:
    rx = dr.uniform(cfg.colon_radius)
    ry = rx * dr.uniform(cfg.colon_ellipticity)
    centre = jnp.zeros(3, f32)
    inv_r2 = jnp.stack([1.0 / rx**2, 1.0 / ry**2, jnp.asarray(0.0, f32)])
    fold_period, fold_strength = dr.uniform(cfg.colon_fold_period), dr.uniform(cfg.colon_fold_strength)
  anchor = jnp.array([0.0, 0.0, cfg.anchor_z], f32)

  def wall_point(direction_3):
    return anchor + ray_wall(anchor, direction_3, centre, inv_r2) * direction_3

  deg = math.pi / 180.0
  if cfg.lumen == "stomach":
    polar_range = cfg.cc_polar_deg if task == "cc" else cfg.target_polar_deg
  else:
    polar_range = cfg.colon_cc_polar_deg if task == "cc" else cfg.colon_target_polar_deg
  polar = dr.uniform((polar_range[0] * deg, polar_range[1] * deg))
  azimuth = dr.uniform((0.0, 2.0 * math.pi))
  foot = wall_point(_direction(polar, azimuth))
  normal = wall_normal(foot, centre, inv_r2)
  t1, t2 = _tangent_frame(normal)

  mucosa = jnp.array([0.85, 0.22, 0.15], f32) * dr.uniform(((0.88, 0.85, 0.8), (1.08, 1.12, 1.2)))
  polyp_radius = dr.uniform(cfg.polyp_radius)
  polyp_centre = foot + normal * polyp_radius * dr.uniform(cfg.polyp_lift)
  # Polyps: a touch paler / more orange than the surrounding mucosa.
  polyp_rgb = mucosa * dr.uniform(((1.02, 1.15, 1.1), (1.15, 1.45, 1.45)))

  h = cfg.patch_harmonics
  if task == "cc":
    patch_radius = dr.uniform(cfg.lesion_radius)
    patch_rgb = jnp.array([0.55, 0.12, 0.10], f32) * dr.uniform(((0.8,) * 3, (1.15,) * 3))
  else:
    patch_radius = dr.uniform(cfg.patch_radius)
    # Abnormal regions are either pale/whitish (atrophy, scarring) or darker red-brown (erythema/haemorrhage):
    # a tint of the surrounding mucosa, not a flat colour.
    pale = dr.bernoulli(0.5)
    pale_rgb = jnp.minimum(mucosa * dr.uniform(((1.05, 2.0, 2.2), (1.2, 3.0, 3.4))), 0.95)
    dark_rgb = mucosa * dr.uniform(((0.4, 0.2, 0.3), (0.6, 0.35, 0.5)))
    patch_rgb = jnp.where(pale, pale_rgb, dark_rgb)
  harm_amp = dr.uniform(cfg.patch_irregularity) * dr.dirichlet_ones(h)
  harm_phase = dr.uniform((0.0, 2.0 * math.pi), (h,))

  k = cfg.n_markers
  ring_scale = 1.0 if cfg.lumen == "stomach" else cfg.colon_ring_scale
  ring_r = ring_scale * dr.uniform(cfg.ring_radius)
  alpha = (dr.uniform((0.0, 2.0 * math.pi)) + 2.0 * math.pi * jnp.arange(k) / k
           + dr.uniform((-0.15, 0.15), (k,)))
  ring_pts = foot + ring_r * (jnp.cos(alpha)[:, None] * t1 + jnp.sin(alpha)[:, None] * t2)
  marker_dirs = _normalize(ring_pts - anchor)
  markers = jax.vmap(wall_point)(marker_dirs)

  nb = cfg.n_bubbles
  b_dirs = _direction(dr.uniform((0.0, 50.0 * deg), (nb,)), dr.uniform((0.0, 2 * math.pi), (nb,)))
  b_present = dr.bernoulli(cfg.bubble_prob, (nb,))
  b_radii = jnp.where(b_present, dr.uniform(cfg.bubble_radius, (nb,)), 0.0)
  b_foot = jax.vmap(wall_point)(b_dirs)
  b_centres = b_foot + jax.vmap(wall_normal, (0, None, None))(b_foot, centre, inv_r2) * b_radii[:, None]

  radius_y = 1.0 / jnp.sqrt(inv_r2[1])
  fluid_y = centre[1] - radius_y * dr.uniform((0.55, 0.8))
  blur = jnp.where(dr.bernoulli(cfg.blur_prob), dr.uniform(cfg.blur_px), 0.0)

  return Scene(
      task=task, centre_3=centre, inv_r2_3=inv_r2, fold_period=fold_period, fold_strength=fold_strength,
      tex_offset_3=dr.uniform((0.0, 512.0), (3,)), tex_freq=dr.uniform(cfg.tex_freq),
      vessel_freq=dr.uniform(cfg.vessel_freq), vessel_width=dr.uniform(cfg.vessel_width),
      vessel_strength=dr.uniform(cfg.vessel_strength), bump_strength=dr.uniform(cfg.bump_strength),
      mucosa_rgb_3=mucosa, light_power=dr.uniform(cfg.light_power),
      spec_strength=dr.uniform(cfg.spec_strength), shininess=dr.uniform(cfg.shininess),
      polyp_centre_3=polyp_centre, polyp_radius=polyp_radius, polyp_rgb_3=polyp_rgb,
      patch_centre_3=foot, patch_normal_3=normal, patch_t1_3=t1, patch_radius=patch_radius,
      patch_harm_amp_h=harm_amp, patch_harm_phase_h=harm_phase, patch_rgb_3=patch_rgb,
      marker_centres_k3=markers, marker_radius=ring_scale * dr.uniform(cfg.marker_radius),
      fluid_on=dr.bernoulli(cfg.fluid_prob), fluid_y=fluid_y,
      bubble_centres_b3=b_centres, bubble_radii_b=b_radii, blur_px=blur,
      time=jnp.asarray(0.0, f32), motion_amp=jnp.asarray(cfg.motion_amp, f32),
      motion_shift=jnp.asarray(cfg.motion_shift, f32), motion_freq=dr.uniform(cfg.motion_freq_hz),
      motion_phase=dr.uniform((0.0, 2.0 * math.pi)),
  )


def patch_boundary_radius(scene: Scene, angle: jax.Array) -> jax.Array:
  """AR boundary radius (rest frame, metres) at tangent-plane angle `angle` (any shape)."""
  wave = 0.0
  for i in range(scene.patch_harm_amp_h.shape[-1]):  # static, a few harmonics
    wave = wave + scene.patch_harm_amp_h[..., i] * jnp.cos((i + 2) * angle + scene.patch_harm_phase_h[..., i])
  return scene.patch_radius * (1.0 + wave)


def constant_curvature_pose(theta1: jax.Array, theta2: jax.Array, length: float) -> tuple[jax.Array, jax.Array]:
  """Tip camera pose of a constant-curvature bending section of `length` starting at the origin along +z.

  theta1 bends towards -x (image right of the straight camera, see below), theta2 towards +y (up); radians.
  Returns (pos_3, rot_33) in MuJoCo's camera convention: rot columns are the camera's x (image right), y (image
  up), z (backwards; the camera looks along -z). The straight camera looks along world +z with image up = +y,
  so image right = world -x.
  A stand-in for the robot's kinematics (contact sheet, tests); the MJX robot supplies real poses.
  """
  bx, by = -theta1, theta2  # bending direction in world xy (image right is world -x)
  phi = jnp.sqrt(bx * bx + by * by)
  safe = jnp.maximum(phi, 1e-6)
  b = jnp.stack([bx / safe, by / safe, jnp.zeros_like(phi)])
  z = jnp.array([0.0, 0.0, 1.0])
  # Arc: lateral offset L(1-cos)/phi, axial L sin/phi (-> L as phi -> 0).
  lateral = jnp.where(phi > 1e-4, length * (1.0 - jnp.cos(phi)) / safe, 0.5 * length * phi)
  axial = jnp.where(phi > 1e-4, length * jnp.sin(phi) / safe, length)
  pos = lateral * b + axial * z
  # Rotation by phi about k = z x b maps z to cos(phi) z + sin(phi) b (Rodrigues).
  k = jnp.cross(z, b)
  kx = jnp.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
  rot_bend = jnp.eye(3) + jnp.sin(phi) * kx + (1.0 - jnp.cos(phi)) * (kx @ kx)
  straight = jnp.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]).T  # columns: x_cam, y_cam, z_cam
  return pos, rot_bend @ straight


def sample_tip_pose(key: jax.Array, scene: Scene | None = None, max_bend_rad: float = 0.9, length: float = 0.02,
                    jitter_rad: float = 0.45) -> tuple[jax.Array, jax.Array]:
  """A random tip pose (constant-curvature stand-in for the robot).

  Without a scene: uniform bending angles in +-max_bend_rad. With a scene: bending aimed at a random one of its
  targets plus uniform +-jitter_rad, so the target is usually in view, sometimes centred, sometimes at the edge.
  """
  k1, k2, k3 = jax.random.split(key, 3)
  th = jax.random.uniform(k1, (2,), minval=-max_bend_rad, maxval=max_bend_rad)
  if scene is not None:
    centres = target_centres(scene)
    aim = centres[jax.random.randint(k2, (), 0, centres.shape[0])] - jnp.array([0.0, 0.0, length])
    polar = jnp.arctan2(jnp.sqrt(aim[0] ** 2 + aim[1] ** 2), aim[2])
    azimuth = jnp.arctan2(aim[1], aim[0])
    # The tip's tangent turns by ~the bending angle; 1.3x compensates for the tip's lateral shift.
    bend = jnp.minimum(1.3 * polar, max_bend_rad)
    th = jnp.stack([-bend * jnp.cos(azimuth), bend * jnp.sin(azimuth)])
    th = th + jax.random.uniform(k3, (2,), minval=-jitter_rad, maxval=jitter_rad)
  return constant_curvature_pose(th[0], th[1], length)
