"""Tendon-driven continuum endoscope bending section in MJX.

The bending section is a chain of `n_segments` small capsules; each segment has a pair of hinges (about world x and
y at rest). Two fixed tendons couple the hinges: tendon 1 sums the y-hinges (bending right/left), tendon 2 sums the
x-hinges (bending up/down). A position servo on each tendon plays the motor-driven knob, joint stiffness plays the
elastic backbone, so at rest the section bends with uniform curvature; the servo target is the motor angle over
the static gain n kp / (k_joint + n kp), so the total bending angle equals the motor angle (the paper's linear
mapping alpha = k theta with k = 1). The chain is heavily damped: within 0.1% of equilibrium after one env step.

Frames (shared with the scene and renderer, see `scene.py`): the endoscope base is at the origin looking along
world +z, +y is up; metres. The tip camera uses MuJoCo's convention (camera x right, y up, looking along -z): the
straight camera has image right = world -x and image up = world +y. Hinge axes point along -y (theta1) and -x
(theta2) so theta1 > 0 turns the view right and theta2 > 0 turns it up, matching the paper's action vectors
([1, 1] = upper right).

Realism options the paper's limitations name, all off by default (the paper assumes a linear, immediate mapping):
motor-to-bending non-linearity, backlash (dead-band), actuation delay in env steps. They act on the motor command
before it reaches the servo (`actuate`), so the physics stays a plain MJX model.

Contacts and constraints are disabled (nothing touches; limits are enforced on the motor command), which keeps the
MJX compile small: see DESIGN.md, "The stack as measured here".
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx


@dataclasses.dataclass(frozen=True)
class RobotConfig:
  """Bending section, motors and physics. Lengths in metres, angles in radians, times in seconds."""
  n_segments: int = 4
  segment_length: float = 0.005           # 4 x 5 mm = 20 mm bending section; straight tip at z = 0.02
  radius: float = 0.0045                  # 9 mm outer diameter
  segment_mass: float = 0.0005
  # Stiffness/damping/gain are chosen so the chain is heavily damped and within 0.1% of its equilibrium after
  # one env step (quasi-static bending, as the paper's motor-angle model assumes) yet stable with explicit springs.
  joint_stiffness: float = 0.1            # N m / rad, per hinge
  joint_damping: float = 0.0004           # N m s / rad, per hinge (integrated implicitly by Euler)
  joint_armature: float = 0.0             # kg m^2
  motor_kp: float = 0.075                 # servo gain on the tendon (N m / rad)
  motor_limit: tuple[float, float] = (1.0, 1.0)      # |theta1|, |theta2| limits (total bending angle, rad)
  delta_theta: tuple[float, float] = (0.05, 0.05)    # (delta theta1, delta theta2) per action (eq. 1)
  timestep: float = 0.002
  substeps: int = 10                      # physics steps per env step (20 ms)
  integrator: str = "Euler"
  gravity: float = 0.0                    # m/s^2 along world -y (down) if non-zero
  # Realism options (paper limitations): 0 = off.
  nonlinearity: float = 0.0               # beta in f(u) = (1 - beta) u + beta u^3, u = theta / limit
  backlash: float = 0.0                   # dead-band width (rad) between command and knob output
  delay_steps: int = 0                    # actuation delay in env steps

  def __post_init__(self):
    if self.n_segments < 1:
      raise ValueError(f"RobotConfig.n_segments must be >= 1, got {self.n_segments}")
    if not 0.0 <= self.nonlinearity < 1.0:
      raise ValueError(f"RobotConfig.nonlinearity must be in [0, 1) (monotone mapping), got {self.nonlinearity}")
    if self.delay_steps < 0 or self.backlash < 0:
      raise ValueError("RobotConfig.delay_steps and backlash must be >= 0")
    if self.integrator not in ("Euler", "RK4", "implicitfast"):
      raise ValueError(f"RobotConfig.integrator {self.integrator!r} not supported by MJX")


def to_mjcf(cfg: RobotConfig) -> str:
  """The MJCF of the bending section; body i is `seg{i}`, the tip camera is `tip`."""
  seg_len, r = cfg.segment_length, cfg.radius

  def body(i: int) -> str:
    pos = "0 0 0" if i == 0 else f"0 0 {seg_len}"
    inner = body(i + 1) if i + 1 < cfg.n_segments else (
        f'<camera name="tip" pos="0 0 {seg_len}" xyaxes="-1 0 0 0 1 0"/>'
        f'<site name="tip" pos="0 0 {seg_len}"/>')
    return (f'<body name="seg{i}" pos="{pos}">'
            f'<joint name="jx{i}" axis="-1 0 0"/>'
            f'<joint name="jy{i}" axis="0 -1 0"/>'
            f'<geom type="capsule" fromto="0 0 0 0 0 {seg_len}" size="{r}" mass="{cfg.segment_mass}"/>'
            f'{inner}</body>')

  def tendon(name: str, axis: str) -> str:
    joints = "".join(f'<joint joint="j{axis}{i}" coef="1"/>' for i in range(cfg.n_segments))
    return f'<fixed name="{name}">{joints}</fixed>'

  # Servo targets are motor angles divided by the static gain, so the total bending angle equals the motor angle.
  l1, l2 = (lim / bending_gain(cfg) for lim in cfg.motor_limit)
  return f"""<mujoco model="endoscope_bending_section">
  <compiler angle="radian"/>
  <option timestep="{cfg.timestep}" integrator="{cfg.integrator}" gravity="0 {-cfg.gravity} 0">
    <flag contact="disable" constraint="disable"/>
  </option>
  <default>
    <joint type="hinge" limited="false" stiffness="{cfg.joint_stiffness}" damping="{cfg.joint_damping}"
           armature="{cfg.joint_armature}"/>
    <geom contype="0" conaffinity="0" rgba="0.2 0.2 0.2 1"/>
  </default>
  <worldbody>{body(0)}</worldbody>
  <tendon>{tendon("theta1", "y")}{tendon("theta2", "x")}</tendon>
  <actuator>
    <position name="m1" tendon="theta1" kp="{cfg.motor_kp}" ctrllimited="true" ctrlrange="{-l1} {l1}"/>
    <position name="m2" tendon="theta2" kp="{cfg.motor_kp}" ctrllimited="true" ctrlrange="{-l2} {l2}"/>
  </actuator>
</mujoco>"""


def build_model(cfg: RobotConfig) -> tuple[mujoco.MjModel, mjx.Model]:
  """MuJoCo model (host) and its MJX counterpart (device)."""
  mj_model = mujoco.MjModel.from_xml_string(to_mjcf(cfg))
  return mj_model, mjx.put_model(mj_model)


def bending_gain(cfg: RobotConfig) -> float:
  """Static total bending angle per unit servo target (joint springs against the servo): n kp / (k + n kp)."""
  n_kp = cfg.n_segments * cfg.motor_kp
  return n_kp / (cfg.joint_stiffness + n_kp)


# ---------------------------------------------------------------------------------------------- actuation

@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Actuation:
  """Per-env actuator state: commands in flight (delay) and the knob output position (backlash)."""
  queue_d2: jax.Array     # (delay_steps + 1, 2): queue_d2[0] is applied next
  knob_2: jax.Array       # knob output angle after backlash


def init_actuation(cfg: RobotConfig, theta_2: jax.Array) -> Actuation:
  theta_2 = jnp.asarray(theta_2, jnp.float32)
  return Actuation(queue_d2=jnp.tile(theta_2[None], (cfg.delay_steps + 1, 1)), knob_2=theta_2)


def actuate(cfg: RobotConfig, act: Actuation, theta_cmd_2: jax.Array) -> tuple[Actuation, jax.Array]:
  """Pushes a motor command through delay, backlash and the bending non-linearity; returns the servo targets."""
  queue = jnp.concatenate([act.queue_d2[1:], theta_cmd_2[None]], axis=0)
  applied = queue[0]
  half = 0.5 * cfg.backlash
  knob = jnp.clip(act.knob_2, applied - half, applied + half)  # the knob only moves once the slack is taken up
  limit = jnp.asarray(cfg.motor_limit, jnp.float32)
  u = knob / limit
  bend = limit * ((1.0 - cfg.nonlinearity) * u + cfg.nonlinearity * u ** 3)
  return Actuation(queue_d2=queue, knob_2=knob), bend / bending_gain(cfg)


def action_delta(cfg: RobotConfig, action_2: jax.Array) -> jax.Array:
  """Eq. 1: motor increment (a1 delta theta1, a2 delta theta2) for an action vector in {-1, 0, 1}^2."""
  return jnp.asarray(action_2, jnp.float32) * jnp.asarray(cfg.delta_theta, jnp.float32)


def clamp_theta(cfg: RobotConfig, theta_2: jax.Array) -> jax.Array:
  limit = jnp.asarray(cfg.motor_limit, jnp.float32)
  return jnp.clip(theta_2, -limit, limit)


@functools.partial(jax.jit, static_argnums=0)
def physics_step(cfg: RobotConfig, model: mjx.Model, data: mjx.Data, ctrl_2: jax.Array) -> mjx.Data:
  """One env step of physics: `substeps` MJX steps holding the servo targets.

  Camera poses in the result come from the forward pass of the last substep (one substep, 2 ms, before the final
  joint angles; the chain has settled by then). Jitted on its own so that reset, step and the oracle's look-ahead
  reuse one trace of MJX (tracing it dominates the compile time on CPU).
  """
  return jax.lax.fori_loop(0, cfg.substeps, lambda _, d: mjx.step(model, d), data.replace(ctrl=ctrl_2))


def camera_pose(data: mjx.Data) -> tuple[jax.Array, jax.Array]:
  """Tip camera position (3,) and rotation (3, 3) with MuJoCo's convention (columns: cam x, y, z axes)."""
  return data.cam_xpos[0], data.cam_xmat[0].reshape(3, 3)


def _axis_rotation(axis: int, angle: jax.Array) -> jax.Array:
  """Rotation by `angle` about world axis `axis` (0 = x, 1 = y)."""
  c, s = jnp.cos(angle), jnp.sin(angle)
  if axis == 0:
    return jnp.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
  return jnp.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def equilibrium_pose(cfg: RobotConfig, theta_2: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Tip camera pose at the static equilibrium of motor angles theta (every hinge of an axis at theta / n):
  the chain's forward kinematics in closed form (no MJX), for resets. Same convention as `camera_pose`."""
  n = cfg.n_segments
  # Hinge axes are -x (theta2) and -y (theta1): rotating by q about -a is rotating by -q about a.
  seg_rot = _axis_rotation(0, -theta_2[1] / n) @ _axis_rotation(1, -theta_2[0] / n)
  step = jnp.array([0.0, 0.0, cfg.segment_length])
  pos, rot = jnp.zeros(3), jnp.eye(3)
  for _ in range(n):  # static and short
    rot = rot @ seg_rot
    pos = pos + rot @ step
  straight = jnp.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]).T  # columns: camera x, y, z
  return pos, rot @ straight


def tip_workspace(cfg: RobotConfig, n_grid: int = 9) -> np.ndarray:
  """Static tip-camera positions (n_grid^2, 3) over a grid of motor angles spanning the limits (host, MuJoCo).

  At equilibrium every hinge of an axis carries theta / n (the servo target is theta / gain). Used to check
  analytically that the camera stays inside the lumen for every reachable command.
  """
  mj_model = mujoco.MjModel.from_xml_string(to_mjcf(cfg))
  mj_data = mujoco.MjData(mj_model)
  out = []
  for t1 in np.linspace(-cfg.motor_limit[0], cfg.motor_limit[0], n_grid):
    for t2 in np.linspace(-cfg.motor_limit[1], cfg.motor_limit[1], n_grid):
      mj_data.qpos[0::2] = t2 / cfg.n_segments  # x-hinges (theta2)
      mj_data.qpos[1::2] = t1 / cfg.n_segments  # y-hinges (theta1)
      mujoco.mj_forward(mj_model, mj_data)
      out.append(mj_data.cam_xpos[0].copy())
  return np.asarray(out)


def max_tip_radius(cfg: RobotConfig) -> float:
  """Largest lateral (x-y) distance of the tip camera from the endoscope axis over the motor range."""
  p = tip_workspace(cfg)
  return float(np.max(np.hypot(p[:, 0], p[:, 1])))
