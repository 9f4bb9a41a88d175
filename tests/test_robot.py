"""The MJX bending section: model structure, kinematics against an independent numpy chain, quasi-static bending,
MJX against MuJoCo C, and the actuation model (eq. 1, limits, delay, backlash, non-linearity)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from endovla_jax.sim import robot as rb

CFG = rb.RobotConfig()


@pytest.fixture(scope="module")
def model():
  return rb.build_model(CFG)


def _rot(axis, angle):
  """Rotation matrix about a unit axis (Rodrigues), numpy."""
  axis = np.asarray(axis, float) / np.linalg.norm(axis)
  k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
  return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _reference_tip(theta1, theta2, cfg=CFG):
  """Tip camera pose of the chain by hand: each segment rotates about (-x) by theta2/n then (-y) by theta1/n at its
  base and extends seg_len along its z; the straight camera has columns (-x, +y, -z)."""
  n = cfg.n_segments
  pos, rot = np.zeros(3), np.eye(3)
  for i in range(n):
    if i:
      pos = pos + rot @ np.array([0, 0, cfg.segment_length])
    rot = rot @ _rot([-1, 0, 0], theta2 / n) @ _rot([0, -1, 0], theta1 / n)
  pos = pos + rot @ np.array([0, 0, cfg.segment_length])
  return pos, rot @ np.array([[-1.0, 0, 0], [0, 1, 0], [0, 0, -1]]).T


def _forward(mj_model, theta1, theta2, n=CFG.n_segments):
  data = mujoco.MjData(mj_model)
  data.qpos[0::2], data.qpos[1::2] = theta2 / n, theta1 / n
  mujoco.mj_forward(mj_model, data)
  return data


def test_model_structure(model):
  mj_model, _ = model
  n = CFG.n_segments
  assert mj_model.nbody == n + 1 and mj_model.njnt == 2 * n and mj_model.nu == 2 and mj_model.ncam == 1
  assert np.all(mj_model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE)
  assert np.all(mj_model.geom_contype == 0) and np.all(mj_model.geom_conaffinity == 0)
  assert mj_model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
  assert mj_model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
  # Two fixed tendons: theta1 sums the y-hinges (odd dofs), theta2 the x-hinges (even dofs).
  assert mj_model.ntendon == 2 and np.all(mj_model.wrap_type == mujoco.mjtWrap.mjWRAP_JOINT)
  for t, parity in ((0, 1), (1, 0)):
    adr, num = mj_model.tendon_adr[t], mj_model.tendon_num[t]
    assert sorted(mj_model.wrap_objid[adr:adr + num]) == list(range(parity, 2 * n, 2))
  assert np.all(mj_model.actuator_trntype == mujoco.mjtTrn.mjTRN_TENDON)
  np.testing.assert_allclose(mj_model.actuator_ctrlrange[:, 1], np.array(CFG.motor_limit) / rb.bending_gain(CFG))


@pytest.mark.parametrize("theta", [(0.0, 0.0), (0.7, 0.0), (0.0, -0.5), (0.6, 0.9), (-1.0, 1.0)])
def test_kinematics_match_numpy_chain(model, theta):
  data = _forward(model[0], *theta)
  pos, rot = _reference_tip(*theta)
  np.testing.assert_allclose(data.cam_xpos[0], pos, atol=1e-9)
  np.testing.assert_allclose(data.cam_xmat[0].reshape(3, 3), rot, atol=1e-9)


def test_bending_directions(model):
  """theta1 > 0 turns the view towards the straight camera's image right (world -x); theta2 > 0 towards up (+y)."""
  straight = _forward(model[0], 0.0, 0.0).cam_xmat[0].reshape(3, 3)
  right, up = straight[:, 0], straight[:, 1]
  view = lambda d: -d.cam_xmat[0].reshape(3, 3)[:, 2]  # noqa: E731  (the camera looks along -z)
  assert view(_forward(model[0], 0.3, 0.0)) @ right > 0.25
  assert view(_forward(model[0], 0.0, 0.3)) @ up > 0.25
  assert abs(view(_forward(model[0], 0.3, 0.0)) @ up) < 1e-9


def test_quasi_static_bending(model):
  """From rest, a motor command is reached (total bending = command) within 0.5% after one env step."""
  mj_model, _ = model
  data = mujoco.MjData(mj_model)
  cmd = np.array([0.8, -0.6])
  data.ctrl[:] = cmd / rb.bending_gain(CFG)
  for step in range(3):
    for _ in range(CFG.substeps):
      mujoco.mj_step(mj_model, data)
    if step >= 1:
      np.testing.assert_allclose(data.ten_length, cmd, rtol=5e-3)
  np.testing.assert_allclose(data.qpos[1::2], cmd[0] / CFG.n_segments, rtol=5e-3)  # uniform curvature


def test_mjx_matches_mujoco(model):
  mj_model, mx = model
  ctrl = np.array([0.4, 0.2]) / rb.bending_gain(CFG)
  data = mujoco.MjData(mj_model)
  data.ctrl[:] = ctrl
  for _ in range(CFG.substeps):
    mujoco.mj_step(mj_model, data)
  out = rb.physics_step(CFG, mx, mjx.make_data(mx), jnp.asarray(ctrl, jnp.float32))
  np.testing.assert_allclose(np.asarray(out.qpos), data.qpos, atol=1e-4)
  np.testing.assert_allclose(np.asarray(out.ten_length), data.ten_length, atol=1e-4)


def test_tip_workspace_is_reference_chain():
  pts = rb.tip_workspace(CFG, n_grid=3)
  lim = CFG.motor_limit
  np.testing.assert_allclose(pts[0], _reference_tip(-lim[0], -lim[1])[0], atol=1e-9)
  assert rb.max_tip_radius(CFG) == pytest.approx(np.max(np.hypot(*rb.tip_workspace(CFG).T[:2])))


def test_action_delta_and_clamp():
  cfg = rb.RobotConfig(delta_theta=(0.05, 0.03), motor_limit=(1.0, 0.5))
  np.testing.assert_allclose(rb.action_delta(cfg, jnp.array([1, -1])), [0.05, -0.03])
  np.testing.assert_allclose(rb.action_delta(cfg, jnp.array([0, 0])), [0.0, 0.0])
  np.testing.assert_allclose(rb.clamp_theta(cfg, jnp.array([1.2, -0.7])), [1.0, -0.5])


def test_actuation_delay_backlash_nonlinearity():
  gain = rb.bending_gain(rb.RobotConfig())
  # Delay: a command reaches the servo `delay_steps` env steps later.
  cfg = rb.RobotConfig(delay_steps=2)
  act = rb.init_actuation(cfg, jnp.zeros(2))
  outs = []
  for cmd in ([0.1, 0.0], [0.2, 0.0], [0.3, 0.0], [0.3, 0.0]):
    act, ctrl = rb.actuate(cfg, act, jnp.array(cmd))
    outs.append(float(ctrl[0]) * gain)
  np.testing.assert_allclose(outs, [0.0, 0.0, 0.1, 0.2], atol=1e-6)
  # Backlash: the knob follows the command only once the slack (width b) is taken up (numpy dead-band reference).
  cfg = rb.RobotConfig(backlash=0.1)
  act = rb.init_actuation(cfg, jnp.zeros(2))
  knob, ref = [], 0.0
  for cmd in (0.03, 0.08, 0.2, 0.15, 0.1, 0.22):
    act, ctrl = rb.actuate(cfg, act, jnp.array([cmd, 0.0]))
    ref = min(max(ref, cmd - 0.05), cmd + 0.05)
    knob.append((float(ctrl[0]) * gain, ref))
  np.testing.assert_allclose(*zip(*knob), atol=1e-6)
  # Non-linearity: monotone, odd, limits map to limits, weaker gain near zero.
  cfg = rb.RobotConfig(nonlinearity=0.4)
  cmds = jnp.linspace(-1.0, 1.0, 41)
  bend = jax.vmap(lambda c: rb.actuate(cfg, rb.init_actuation(cfg, jnp.zeros(2)), jnp.array([c, c]))[1][0])(cmds)
  bend = np.asarray(bend) * gain
  assert np.all(np.diff(bend) > 0)
  np.testing.assert_allclose(bend[[0, -1]], [-1.0, 1.0], atol=1e-6)
  np.testing.assert_allclose(bend, -bend[::-1], atol=1e-6)
  assert abs(bend[21] - bend[20]) < 0.05 * 0.7


def test_config_validation():
  with pytest.raises(ValueError, match="nonlinearity"):
    rb.RobotConfig(nonlinearity=1.0)
  with pytest.raises(ValueError, match="integrator"):
    rb.RobotConfig(integrator="Verlet")


@pytest.mark.parametrize("theta", [(0.0, 0.0), (0.7, -0.2), (-1.0, 1.0)])
def test_equilibrium_pose_matches_mujoco(model, theta):
  data = _forward(model[0], *theta)
  pos, rot = rb.equilibrium_pose(CFG, jnp.asarray(theta, jnp.float32))
  np.testing.assert_allclose(pos, data.cam_xpos[0], atol=1e-6)
  np.testing.assert_allclose(rot, data.cam_xmat[0].reshape(3, 3), atol=1e-6)
