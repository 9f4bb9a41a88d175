"""Scenes and the tip-camera renderer: geometry conventions, exact GT boxes, determinism, no NaN, jit time."""

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from endovla_jax.sim import render as R
from endovla_jax.sim import scene as S

CFG = R.RenderConfig(height=96, width=96, return_maps=True)
SCFG = S.SceneConfig()
_COMPILE_S = {}


@pytest.fixture(scope="module")
def render_fn():
  """One jitted (scene, pos, rot) -> RenderOut shared by the tests (one trace per task)."""
  fn = jax.jit(lambda sc, p, r: R.render(sc, p, r, CFG))

  def call(scene, pos, rot):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(scene, pos, rot))
    _COMPILE_S.setdefault(scene.task, time.perf_counter() - t0)
    return out
  return call


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def _scene_and_pose(key, task, scfg, jitter):
  scene = S.sample_scene(key, task, scfg)
  pos, rot = S.sample_tip_pose(jax.random.fold_in(key, 1), scene, jitter_rad=jitter)
  return scene, pos, rot


def scene_and_pose(seed, task, scfg=SCFG, jitter=0.25):
  return _scene_and_pose(jax.random.key(seed), task, scfg, jitter)


_sample = jax.jit(S.sample_scene, static_argnums=(1, 2))


def quadric(scene, p_n3):
  return np.sum(np.asarray(scene.inv_r2_3) * (np.asarray(p_n3) - np.asarray(scene.centre_3)) ** 2, axis=-1)


def expected_box(u, v, hw):
  """Pixel box covering the pixel centres inside the continuous projected extent of the in-frame points."""
  keep = (u >= 0) & (u < hw[1]) & (v >= 0) & (v < hw[0])
  u, v = u[keep], v[keep]
  x0 = max(np.ceil(u.min() - 0.5), 0)
  x1 = min(np.floor(u.max() - 0.5), hw[1] - 1)
  y0 = max(np.ceil(v.min() - 0.5), 0)
  y1 = min(np.floor(v.max() - 0.5), hw[0] - 1)
  return np.array([x0, y0, x1 - x0 + 1, y1 - y0 + 1])


def test_camera_convention_and_projection():
  pos, rot = S.constant_curvature_pose(0.0, 0.0, 0.02)
  np.testing.assert_allclose(pos, [0, 0, 0.02], atol=1e-7)
  look = -np.asarray(rot)[:, 2]
  np.testing.assert_allclose(look, [0, 0, 1], atol=1e-7)  # the straight tip looks along +z
  np.testing.assert_allclose(np.asarray(rot)[:, 1], [0, 1, 0], atol=1e-7)  # image up = world +y
  pts = jnp.array([[0, 0, 0.1], [-0.01, 0, 0.1], [0, 0.01, 0.1], [0, 0, -0.1]])
  u, v, front = R.project_point(pts, pos, rot, CFG)
  assert np.allclose([u[0], v[0]], [48, 48]) and bool(front[0]) and not bool(front[3])
  assert u[1] > 48 and np.isclose(v[1], 48)  # world -x is image right
  assert v[2] < 48 and np.isclose(u[2], 48)  # world +y is image up
  # Positive theta1 turns the camera right, positive theta2 turns it up (the action convention).
  _, rot_r = S.constant_curvature_pose(0.3, 0.0, 0.02)
  _, rot_u = S.constant_curvature_pose(0.0, 0.3, 0.02)
  assert float(-rot_r[:, 2] @ rot[:, 0]) > 0.2 and float(-rot_u[:, 2] @ rot[:, 1]) > 0.2
  # MuJoCo's cam_xmat is orthonormal with det +1.
  np.testing.assert_allclose(np.asarray(rot_r) @ np.asarray(rot_r).T, np.eye(3), atol=1e-6)
  assert np.isclose(np.linalg.det(np.asarray(rot_r)), 1.0, atol=1e-6)


@pytest.mark.parametrize("lumen", ["stomach", "colon"])
def test_scene_targets_on_the_wall_ahead(lumen):
  scfg = S.SceneConfig(lumen=lumen, n_markers=6)
  for seed in range(5):
    for task in S.TASKS:
      sc = _sample(jax.random.key(seed), task, scfg)
      assert quadric(sc, np.zeros(3)) < 1.0  # the endoscope base is inside the lumen
      np.testing.assert_allclose(quadric(sc, sc.patch_centre_3), 1.0, atol=1e-3)
      np.testing.assert_allclose(quadric(sc, sc.marker_centres_k3), 1.0, atol=1e-3)
      assert float(sc.patch_centre_3[2]) > scfg.anchor_z
      assert sc.num_targets == (6 if task == "cc" else 1)
      # The polyp protrudes into the lumen: its centre is inside or on the wall.
      assert quadric(sc, sc.polyp_centre_3) <= 1.0 + 1e-4


def test_tissue_motion():
  still = S.sample_scene(jax.random.key(3), "cc", SCFG)
  np.testing.assert_array_equal(S.target_centres(S.scene_at_time(still, 1.3)), S.target_centres(still))
  moving = S.sample_scene(jax.random.key(3), "cc", S.SceneConfig(motion_amp=0.05, motion_shift=0.002))
  c0, c1 = S.target_centres(moving), S.target_centres(S.scene_at_time(moving, 1.3))
  assert float(jnp.max(jnp.abs(c1 - c0))) > 1e-4
  # scene_at_time is absolute (never compounds) and targets stay on the moving wall.
  again = S.scene_at_time(S.scene_at_time(moving, 5.0), 1.3)
  np.testing.assert_array_equal(S.target_centres(again), c1)
  np.testing.assert_allclose(quadric(S.deformed(S.scene_at_time(moving, 1.3)), c1), 1.0, atol=1e-3)


def sphere_points(n=40000):
  i = np.arange(n) + 0.5
  phi = np.arccos(1 - 2 * i / n)
  theta = np.pi * (1 + 5**0.5) * i
  return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)


def _yaw(rot, beta):
  """Turn a camera about its own y axis (image up) by beta radians."""
  c, s = np.cos(beta), np.sin(beta)
  return jnp.asarray(np.asarray(rot) @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]), jnp.float32)


def test_polyp_box_equals_projected_geometry(render_fn):
  """Mask box == projected bounds of (sphere inside the lumen): the lumen is convex, so from inside it the wall
  hides exactly the sphere's part outside the lumen; clipping at the frame border included (yaw sweep)."""
  cases = [scene_and_pose(seed, "pp", jitter=0.5) for seed in range(5)]
  sc0, pos0, rot0 = scene_and_pose(0, "pp", jitter=0.0)
  cases += [(sc0, pos0, _yaw(rot0, b)) for b in np.linspace(-1.0, 1.0, 9)]
  checked, clipped = 0, 0
  for sc, pos, rot in cases:
    out = render_fn(sc, pos, rot)
    pts = np.asarray(sc.polyp_centre_3) + float(sc.polyp_radius) * sphere_points()
    pts = pts[quadric(sc, pts) < 1.0]
    u, v, front = (np.asarray(a) for a in R.project_point(jnp.asarray(pts), pos, rot, CFG))
    if not front.all():
      continue
    in_frame = (u > 0.5) & (u < CFG.width - 0.5) & (v > 0.5) & (v < CFG.height - 0.5)
    if in_frame.sum() < 50:  # too little of it in view to compare (sampling density)
      assert not bool(out.visible_k[0]) or int(out.pixels_k[0]) < 30
      continue
    assert bool(out.visible_k[0])
    np.testing.assert_allclose(np.asarray(out.boxes_k4[0]), expected_box(u, v, (CFG.height, CFG.width)), atol=1.0)
    checked += 1
    clipped += not in_frame.all()
  assert checked >= 6 and clipped >= 1, (checked, clipped)


def test_marker_boxes_equal_projected_circles(render_fn):
  """CC marker boxes == projected bounds of {wall points within marker_radius of the centre}, sampled on the
  ellipsoid's own parametrisation (independent of the ray caster)."""
  checked = 0
  for seed in range(4):
    sc, pos, rot = scene_and_pose(100 + seed, "cc", jitter=0.3)
    out = render_fn(sc, pos, rot)
    c, r = np.asarray(sc.centre_3), 1.0 / np.sqrt(np.asarray(sc.inv_r2_3))
    for k in range(sc.num_targets):
      m = np.asarray(sc.marker_centres_k3[k])
      u0 = (m - c) / r
      u0 /= np.linalg.norm(u0)
      e1 = np.cross(u0, [0.0, 1.0, 0.0])
      e1 /= np.linalg.norm(e1)
      e2 = np.cross(u0, e1)
      a, b = np.meshgrid(np.linspace(-0.2, 0.2, 300), np.linspace(-0.2, 0.2, 300))
      dirs = u0 + a.reshape(-1, 1) * e1 + b.reshape(-1, 1) * e2
      dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
      p = c + r * dirs
      p = p[np.linalg.norm(p - m, axis=1) < float(sc.marker_radius)]
      assert len(p) > 200
      u, v, front = (np.asarray(x) for x in R.project_point(jnp.asarray(p), pos, rot, CFG))
      in_frame = (u > 0.5) & (u < CFG.width - 0.5) & (v > 0.5) & (v < CFG.height - 0.5)
      if not front.all() or not in_frame.any():
        assert not bool(out.visible_k[k]) or int(out.pixels_k[k]) <= 2
        np.testing.assert_array_equal(np.asarray(out.boxes_k4[k]) == 0, not bool(out.visible_k[k]))
        continue
      ex = expected_box(u, v, (CFG.height, CFG.width))
      if ex[2] < 2 or ex[3] < 2:  # sub-pixel sliver at the border
        continue
      assert bool(out.visible_k[k])
      np.testing.assert_allclose(np.asarray(out.boxes_k4[k]), ex, atol=1.0)
      checked += 1
  assert checked >= 16


def test_ids_and_boxes_consistent(render_fn):
  sc, pos, rot = scene_and_pose(7, "cc")
  out = render_fn(sc, pos, rot)
  ids = np.asarray(out.ids_hw)
  for k in range(sc.num_targets):
    ys, xs = np.nonzero(ids == k)
    assert bool(out.visible_k[k]) == (len(xs) > 0) and int(out.pixels_k[k]) == len(xs)
    if len(xs):
      np.testing.assert_array_equal(out.boxes_k4[k], [xs.min(), ys.min(), np.ptp(xs) + 1, np.ptp(ys) + 1])
      np.testing.assert_allclose(out.centroids_k2[k], [xs.mean() + 0.5, ys.mean() + 0.5], atol=1e-3)


def test_invisible_target_zero_box(render_fn):
  sc = S.sample_scene(jax.random.key(0), "pp", SCFG)
  pos = jnp.array([0.0, 0.0, 0.02])
  out = render_fn(sc, pos, jnp.eye(3))  # camera -z = world -z: looking backwards, away from every target
  assert not bool(out.visible_k[0]) and np.all(np.asarray(out.boxes_k4) == 0)


def test_same_key_same_frame_bit_identical(render_fn):
  a = render_fn(*scene_and_pose(11, "ar"))
  b = render_fn(*scene_and_pose(11, "ar"))
  for x, y in zip(a, b):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  c = render_fn(*scene_and_pose(12, "ar"))
  assert not np.array_equal(np.asarray(a.rgb_hw3), np.asarray(c.rgb_hw3))
  sc, pos, rot = scene_and_pose(11, "ar")
  noisy = jax.jit(lambda k: R.render(sc, pos, rot, CFG, key=k).rgb_hw3)
  np.testing.assert_array_equal(noisy(jax.random.key(5)), noisy(jax.random.key(5)))


@pytest.mark.parametrize("lumen", ["stomach", "colon"])
def test_no_nan_random_scenes_and_poses(lumen):
  """Every primitive finite (jax_debug_nans) for random scenes, nuisances on, random (also wild) poses."""
  scfg = S.SceneConfig(lumen=lumen, fluid_prob=0.5, bubble_prob=0.7, blur_prob=0.5, motion_amp=0.05)
  cfg = R.RenderConfig(height=32, width=32, return_maps=True)
  keys = jax.random.split(jax.random.key(9), 6)
  for task in S.TASKS:
    scenes = jax.vmap(lambda k: S.scene_at_time(S.sample_scene(k, task, scfg), 0.7))(keys)
    pos, rot = jax.vmap(lambda k: S.sample_tip_pose(k, max_bend_rad=1.6))(keys)
    with jax.debug_nans(True):
      out = jax.block_until_ready(jax.jit(functools.partial(R.render_batch, cfg=cfg))(scenes, pos, rot))
    assert np.isfinite(np.asarray(out.depth_hw)).all()
    assert np.isfinite(np.asarray(out.boxes_k4)).all() and np.isfinite(np.asarray(out.centroids_k2)).all()
    rgb = np.asarray(out.rgb_hw3)
    assert rgb.dtype == np.uint8 and rgb.std(axis=(1, 2, 3)).min() > 1.0  # not blank
    # Looks like mucosa: red dominates on average.
    assert (rgb[..., 0].mean() > rgb[..., 1].mean()) and (rgb[..., 0].mean() > rgb[..., 2].mean())


def test_render_batch_chunked_equals_vmap():
  cfg = R.RenderConfig(height=24, width=24)
  keys = jax.random.split(jax.random.key(4), 4)
  scenes = jax.vmap(lambda k: S.sample_scene(k, "cc", SCFG))(keys)
  pos, rot = jax.vmap(lambda k, s: S.sample_tip_pose(k, s))(keys, scenes)
  full = jax.jit(functools.partial(R.render_batch, cfg=cfg))(scenes, pos, rot)
  chunked = jax.jit(functools.partial(R.render_batch, cfg=cfg, chunk=2))(scenes, pos, rot)
  for x, y in zip(full, chunked):
    if x is not None:
      np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_jit_time(render_fn):
  """Compile + first run of one 96x96 frame per task stays small (measured by the shared fixture)."""
  for task in S.TASKS:
    render_fn(*scene_and_pose(0, task))
  assert max(_COMPILE_S.values()) < 30.0, _COMPILE_S


def _batch_for(task, n=3, seed=21):
  scfg = S.SceneConfig(fluid_prob=0.6, bubble_prob=0.8, blur_prob=0.5, motion_amp=0.05, motion_shift=0.002)
  keys = jax.random.split(jax.random.key(seed), n)
  scenes = jax.vmap(lambda k: S.scene_at_time(S.sample_scene(k, task, scfg), 0.9))(keys)
  pos, rot = jax.vmap(lambda k, s: S.sample_tip_pose(k, s))(keys, scenes)
  return scenes, pos, rot


@pytest.mark.parametrize("task", S.TASKS)
def test_pallas_shader_equals_xla_shader(task):
  """The Pallas kernel (run by the interpreter on CPU) shades with the same code as the vmapped XLA path: same
  target ids and depths, colours within one uint8 step; a frame size that is not a multiple of the pixel block."""
  args = _batch_for(task)
  xla = R.RenderConfig(height=20, width=28, return_maps=True)
  pallas = dataclasses.replace(xla, shader="pallas", pallas_block=128)  # 560 px: 5 blocks, the last one padded
  a = jax.jit(functools.partial(R.render_batch, cfg=xla))(*args)
  b = jax.jit(functools.partial(R.render_batch, cfg=pallas))(*args)
  np.testing.assert_array_equal(np.asarray(a.ids_hw), np.asarray(b.ids_hw))
  np.testing.assert_allclose(np.asarray(a.depth_hw), np.asarray(b.depth_hw), rtol=1e-6)
  assert np.abs(np.asarray(a.rgb_hw3, int) - np.asarray(b.rgb_hw3, int)).max() <= 1
  for x, y in ((a.boxes_k4, b.boxes_k4), (a.visible_k, b.visible_k), (a.pixels_k, b.pixels_k)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  assert np.asarray(a.visible_k).any()  # the comparison saw targets


def test_pallas_shader_lowers_to_triton_for_cuda():
  """Exporting the batched render for CUDA on this CPU-only machine runs Pallas' Triton lowering of the whole
  shader: every primitive it uses has a Triton rule (no GPU needed to catch an unsupported op)."""
  cfg = R.RenderConfig(height=16, width=16, shader="pallas", pallas_block=256)
  fn = jax.jit(functools.partial(R.render_batch, cfg=cfg))
  checks = [jax.export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")]
  for task in S.TASKS:
    shapes = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), _batch_for(task, n=2))
    module = jax.export.export(fn, platforms=["cuda"], disabled_checks=checks)(*shapes).mlir_module()
    assert module.count("__gpu$xla.gpu.triton") == 1 and "endoscope_shader" in module, task


def test_render_config_rejects_bad_shader_settings():
  with pytest.raises(ValueError, match="shader"):
    R.RenderConfig(shader="cuda")
  with pytest.raises(ValueError, match="pallas_block"):
    R.RenderConfig(pallas_block=100)
