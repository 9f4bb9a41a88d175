"""Env API (reset/step jit, no NaN), eq. 1 motor updates and limits under 10^4 random actions, the oracle's success
rate on PP, the CC marker order against the labeler, registry and the lumen check.

One compiled function serves every test: a batched env step whose action is given, random or the oracle's
(`_policy_step`), at a 32x32 frame so the 10^4 rendered steps stay cheap.
"""

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from endovla_jax.data import labels as L
from endovla_jax.data.prompts import ACTION_INDEX, ACTIONS
from endovla_jax.sim import env as E
from endovla_jax.sim import policies as pol
from endovla_jax.sim import render as R
from endovla_jax.sim import robot as rb
from endovla_jax.sim import scene as S

HW = 32
N = 64  # one batch size for every test: one compilation
GIVEN, RANDOM, ORACLE = 0, 1, 2


@pytest.fixture(scope="module")
def env():
  return E.make_env("pp", render={"height": HW, "width": HW})


@pytest.fixture(scope="module")
def fns(env):
  def policy_step(state, key, mode, given):
    nexts = pol.lookahead(env, state)
    action = jnp.select([mode == GIVEN, mode == RANDOM],
                        [given, pol.random_action(key)], pol.oracle_choice(env, state, nexts))
    return env.finish_step(state, *jax.tree.map(lambda x: x[action], nexts)), action

  reset = jax.jit(E.VmapWrapper(env).reset)
  step = jax.jit(jax.vmap(policy_step))
  # CPU seconds of this process, not wall time: other processes on a shared machine slow the wall clock.
  t0 = time.process_time()
  state = reset(jax.random.split(jax.random.key(0), N))
  jax.block_until_ready(step(state, jax.random.split(jax.random.key(1), N), jnp.zeros(N, jnp.int32),
                             jnp.zeros(N, jnp.int32)))
  return reset, step, time.process_time() - t0


def _run(fns, steps, mode, seed=0, given=None):
  reset, step, _ = fns
  n = N
  state = reset(jax.random.split(jax.random.key(seed), n))
  history = [state]
  for t in range(steps):
    keys = jax.random.split(jax.random.fold_in(jax.random.key(seed + 1), t), n)
    g = jnp.zeros(n, jnp.int32) if given is None else jnp.asarray(given[t], jnp.int32)
    state, _ = step(state, keys, jnp.full(n, mode, jnp.int32), g)
    history.append(state)
  return history


def _finite(state):
  leaves = [x for x in jax.tree.leaves(state) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)]
  return all(bool(jnp.all(jnp.isfinite(x))) for x in leaves)


def test_reset_and_step_jit_without_nan(env, fns):
  reset, step, compile_s = fns
  # Budget: 60 s per jitted function on this 2-core CPU (reset, and step with the oracle's look-ahead), in CPU
  # seconds (an upper bound of the wall time on an idle machine); the persistent compilation cache (conftest)
  # makes reruns much faster.
  assert compile_s < 2 * 60.0, f"reset + step jit took {compile_s:.1f} CPU s"
  states = _run(fns, 2, RANDOM)
  for s in states:
    assert _finite(s)
    assert s.obs.shape == (N, HW, HW, 3) and s.obs.dtype == jnp.uint8
    assert s.info["boxes"].shape == (N, 1, 4)
    box, vis = np.asarray(s.info["boxes"][:, 0]), np.asarray(s.info["visible"][:, 0])
    assert np.all(box[vis, :2] >= 0) and np.all(box[vis, :2] + box[vis, 2:] <= HW)
  assert np.all(np.asarray(states[-1].info["step"]) == 2)


def test_random_actions_keep_motors_in_limits(env, fns):
  """64 envs x 160 steps = 10240 random actions: no NaN, commands and servo targets within the limits."""
  limit = np.asarray(env.cfg.robot.motor_limit)
  ctrl_limit = env.mj_model.actuator_ctrlrange[:, 1]
  states = _run(fns, 160, RANDOM, seed=5)
  thetas = np.stack([np.asarray(s.info["theta"]) for s in states])
  assert all(_finite(s) for s in states[::20] + [states[-1]])
  assert np.all(np.abs(thetas) <= limit + 1e-6)
  assert np.all(np.abs(np.stack([np.asarray(s.data.ctrl) for s in states])) <= ctrl_limit + 1e-6)
  assert np.abs(thetas).max() > 0.3  # the walks went somewhere
  # The chain follows the command: total bending (tendon lengths) equals theta after the physics settles.
  np.testing.assert_allclose(np.asarray(states[-1].data.ten_length), thetas[-1], atol=2e-3)


def test_eq1_increments_hold_and_clamp(env, fns):
  """[1,1] adds (dtheta1, dtheta2), [0,0] holds, and commands clamp at the motor limits."""
  d = np.asarray(env.cfg.robot.delta_theta)
  limit = np.asarray(env.cfg.robot.motor_limit)
  n_steps = int(np.ceil(limit.max() / d.min())) + 3
  hold = [ACTION_INDEX[(0, 0)]] * (N - 1)
  plan = [[ACTION_INDEX[(1, -1)]] + hold] * 2 + [[ACTION_INDEX[(1, 1)]] + hold] * n_steps
  states = _run(fns, len(plan), GIVEN, given=plan)
  th = [np.asarray(s.info["theta"]) for s in states]
  np.testing.assert_allclose(th[1][0], [d[0], -d[1]], atol=1e-6)
  np.testing.assert_allclose(th[2][0], [2 * d[0], -2 * d[1]], atol=1e-6)
  np.testing.assert_allclose(th[3][0], [3 * d[0], -d[1]], atol=1e-6)
  np.testing.assert_allclose(th[-1][0], limit, atol=1e-6)  # clamped
  assert all(np.all(t[1] == 0) for t in th)  # held
  # Held pose: the view does not change (only the sensor noise does).
  np.testing.assert_array_equal(np.asarray(states[-1].info["boxes"][1]), np.asarray(states[0].info["boxes"][1]))
  np.testing.assert_allclose(np.asarray(states[-1].data.cam_xpos[1]), np.asarray(states[0].data.cam_xpos[1]),
                             atol=1e-7)


def test_actions_move_the_target_towards_the_centre(env, fns):
  """Sign convention end to end: from a frame labelled with quadrant action a, taking a moves the target's
  projected centre towards the image centre along both axes (target up-right + [1,1] -> it moves down-left)."""
  reset, _, _ = fns
  state = reset(jax.random.split(jax.random.key(11), N))
  label = np.asarray(state.info["label"])
  actions = np.array([ACTION_INDEX[tuple(a)] for a in label])
  after = _run(fns, 1, GIVEN, seed=11, given=[actions])[-1]
  moving = (np.abs(label).sum(1) == 2) & np.asarray(state.info["visible"][:, 0])
  assert moving.sum() >= 8
  project = jax.vmap(env.project_targets)
  before_uv = np.asarray(project(state.info["scene"], state.data)[0][:, 0])
  after_uv = np.asarray(project(after.info["scene"], after.data)[0][:, 0])
  du = (after_uv - before_uv)[moving]
  assert np.all(du[:, 0] * label[moving, 0] < 0)  # a1 = +1 (right): the target moves left in the image
  assert np.all(du[:, 1] * label[moving, 1] > 0)  # a2 = +1 (up): the target moves down (v grows)


def test_oracle_brings_pp_target_into_fr(env, fns):
  """Paper eq. 2's oracle: the GT box centre enters the FR within 30 steps in >= 95% of 64 episodes."""
  states = _run(fns, env.cfg.episode_steps, ORACLE, seed=21)
  entered = np.asarray(states[-1].info["entered_fr"])
  closer = np.asarray(states[-1].info["dist"]) < np.asarray(states[0].info["dist"])
  assert entered.mean() >= 0.95, entered.mean()
  assert (closer | np.asarray(states[0].info["in_fr"])).mean() >= 0.95


def test_random_policy_far_below_oracle(fns):
  states = _run(fns, 30, RANDOM, seed=21)
  assert np.asarray(states[-1].info["entered_fr"]).mean() < 0.6


def test_cc_marker_index_order_is_labeler_anticlockwise():
  """The env's CC target order (marker index + 1) is the labeler's next-anticlockwise marker."""
  cfg = R.RenderConfig(height=400, width=400)
  scenes = jax.jit(jax.vmap(lambda k: S.sample_scene(k, "cc")))(jax.random.split(jax.random.key(3), 64))
  pos, rot = rb.equilibrium_pose(rb.RobotConfig(), jnp.zeros(2))
  u, v, front = jax.jit(jax.vmap(lambda c: R.project_point(c, pos, rot, cfg)))(scenes.marker_centres_k3)
  checked = 0
  for i in range(64):
    vis = np.asarray(front[i]) & (np.asarray(u[i]) > 0) & (np.asarray(u[i]) < 400) & (np.asarray(v[i]) > 0) \
        & (np.asarray(v[i]) < 400)
    if vis.sum() < 8:
      continue
    boxes = np.stack([np.asarray(u[i]) - 1, np.asarray(v[i]) - 1, np.full(8, 2.0), np.full(8, 2.0)], axis=1)
    target, _, _, valid = L.cc_label(boxes, vis, (400, 400))
    current = int(np.argmin((np.asarray(u[i]) - 200) ** 2 + (np.asarray(v[i]) - 200) ** 2))
    assert valid and target == (current + 1) % 8
    checked += 1
  assert checked >= 32


def test_registry_and_overrides():
  assert set(E.registered_tasks()) >= {"pp", "ar", "cc"}
  env = E.make_env("cc", render={"height": 48, "width": 48}, max_steps=7)
  assert env.cfg.task == "cc" and env.cfg.render.height == 48 and env.cfg.episode_steps == 7
  assert E.make_env("ar").cfg.episode_steps == 30 and env.num_targets == env.cfg.scene.n_markers
  assert E.make_env("cc").cfg.episode_steps == 200
  with pytest.raises(ValueError, match="unknown task"):
    E.make_env("xx")
  with pytest.raises(ValueError, match="no field"):
    E.make_env("pp", render={"hieght": 3})
  env_cfg = E.EnvConfig()
  assert env_cfg.fr_radius_px == pytest.approx(20 * np.sqrt(2)) and len(ACTIONS) == 5
  assert dataclasses.replace(env_cfg, render=R.RenderConfig(height=200, width=200)).fr_radius_px == \
      pytest.approx(10 * np.sqrt(2))


def test_tip_stays_inside_lumen_check():
  E.check_tip_in_lumen(rb.RobotConfig(), S.SceneConfig(), 0.002)
  E.check_tip_in_lumen(rb.RobotConfig(), S.SceneConfig(lumen="colon"), 0.002)
  with pytest.raises(ValueError, match="leave the colon lumen"):
    E.check_tip_in_lumen(rb.RobotConfig(segment_length=0.012, motor_limit=(1.5, 1.5)),
                         S.SceneConfig(lumen="colon"), 0.002)


def test_auto_reset_starts_a_fresh_episode():
  """Eager (no outer jit; MJX physics is jitted on its own): after a done state the next step is a new episode."""
  env = E.AutoResetWrapper(E.make_env("pp", render={"height": 16, "width": 16}, max_steps=2))
  state = env.reset(jax.random.key(4))
  dones, steps, episodes, polyps = [], [], [], []
  for _ in range(4):
    state = env.step(state, jnp.int32(0))
    dones.append(bool(state.done))
    steps.append(int(state.info["step"]))
    episodes.append(int(state.info["episode"]))
    polyps.append(np.asarray(state.info["scene"].polyp_centre_3))
  assert dones == [False, True, False, False] and steps == [1, 2, 0, 1] and episodes == [0, 0, 1, 1]
  assert not np.allclose(polyps[1], polyps[2])  # a new scene
  np.testing.assert_allclose(np.asarray(state.info["theta"]), np.asarray(env.cfg.robot.delta_theta))


def test_chunked_batches_equal_vmapped_batches(env, fns):
  """VmapWrapper(chunk=...) maps chunks of vmapped envs (bounded memory): the same states as one vmap."""
  reset, _, _ = fns
  keys = jax.random.split(jax.random.key(7), N)
  chunked = jax.jit(E.VmapWrapper(env, chunk=N // 4).reset)(keys)
  raw = lambda x: jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x
  for a, b in zip(jax.tree.leaves(reset(keys)), jax.tree.leaves(chunked)):
    np.testing.assert_allclose(np.asarray(raw(a)), np.asarray(raw(b)), rtol=1e-5, atol=1e-5)
  with pytest.raises(ValueError, match="multiple of chunk"):
    E.VmapWrapper(env, chunk=5).reset(keys)
