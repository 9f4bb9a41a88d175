"""Baseline policies for one env (jittable; vmap over a batch of states): the paper's oracle and a random policy.

Both return an action index into `prompts.ACTIONS` (index 4 = [0, 0]).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from endovla_jax.data.prompts import ACTIONS
from endovla_jax.sim import robot as rb
from endovla_jax.sim.env import STOP, EndoscopeEnv, State


def lookahead(env: EndoscopeEnv, state: State):
  """The simulated next (theta, actuation, data) of each of the 5 actions, batched on a leading axis of 5."""
  return jax.vmap(lambda a: env.advance(state.info, state.data, a))(jnp.arange(len(ACTIONS)))


def oracle_choice(env: EndoscopeEnv, state: State, nexts, eps_px: float | None = None) -> jax.Array:
  """Paper eq. 2 given the look-ahead `nexts` (see `oracle_action`)."""
  cfg = env.cfg
  info = state.info
  target = info["target"]
  eps = cfg.stop_eps_px if eps_px is None else eps_px
  h, w = cfg.frame_hw
  centre = jnp.array([0.5 * w, 0.5 * h])
  proj_now, front_now = env.project_targets(info["scene"], state.data)
  offset = jnp.where(info["visible"][target] & front_now[target], info["target_uv"] - proj_now[target], 0.0)

  def score(data):
    proj, front = env.project_targets(info["scene"], data)
    pos, rot = rb.camera_pose(data)
    p_cam = (env.target_centres(info["scene"], data.time)[target] - pos) @ rot
    off_axis = jnp.arctan2(jnp.linalg.norm(p_cam[:2]), -p_cam[2])
    pixel = jnp.linalg.norm(proj[target] + offset - centre)
    return jnp.where(front[target], pixel, 1e4 * w + off_axis)

  best = jnp.argmin(jax.vmap(score)(nexts[2])).astype(jnp.int32)
  return jnp.where(info["dist"] <= eps, jnp.int32(STOP), best)


def oracle_action(env: EndoscopeEnv, state: State, eps_px: float | None = None) -> jax.Array:
  """Paper eq. 2: stop when the target centre is within `eps_px` (default `EnvConfig.stop_eps`, 18 px at 400 px)
  of the FR centre, else the action whose simulated next state (motor update + physics, `env.advance`) brings
  the target centre closest to the FR centre.

  The next centre is predicted as the current measured centre (GT box centre) plus the change of the projected 3D
  centre, so the oracle steers the box centre (what the labels use) without rendering the five candidates. The
  target is `state.info["target"]`: for CC the next marker anticlockwise, fixed until it is reached (following
  the per-frame labeler target instead would chase the marker after next once the current marker flips midway).
  Candidates that would put the target behind the camera rank last, by their off-axis angle.
  """
  return oracle_choice(env, state, lookahead(env, state), eps_px)


def random_action(key: jax.Array, include_stop: bool = True) -> jax.Array:
  """Uniform over the 5 actions (or the 4 bending actions with `include_stop=False`)."""
  return jax.random.randint(key, (), 0, len(ACTIONS) if include_stop else len(ACTIONS) - 1, jnp.int32)
