"""A failsafe for lost targets in the closed policy loop (the paper's limitations: no detection of a lost target,
no recovery, no confidence).

Per env, a three-mode state machine between the policy and the robot, one transition per policy decision:
  TRACK   the policy's action is executed. A decision is a *miss* when the parsed output is invalid, its action
          confidence is below `min_confidence`, or its predicted box (I_b) lies outside the frame; `patience`
          consecutive misses switch to HOLD.
  HOLD    the robot holds position ([0, 0]) for `hold_decisions` decisions, waiting for a re-detection; then SEARCH.
  SEARCH  a slow outward Archimedean spiral of motor targets around the motor angles where the search began
          (`spiral_pitch` between turns, `spiral_speed` of motor angle per decision), each decision taking the
          action whose increment (eq. 1) lands closest to the next spiral point.
A detection (a decision that is not a miss) in HOLD or SEARCH is a *recovery*: back to TRACK, executing that
decision's action. Everything is jnp on one env (`step`), vmapped over the batch by the caller; `counts` derives
the episode metrics (holds, searches, recoveries, decisions in failsafe) from the recorded modes.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from endovla_jax.data.prompts import ACTIONS
from endovla_jax.sim import robot as rb

TRACK, HOLD, SEARCH = 0, 1, 2
STOP = len(ACTIONS) - 1  # [0, 0]
assert ACTIONS[STOP] == (0, 0)


@dataclasses.dataclass(unsafe_hash=True)  # not frozen: it is a Hydra schema node; hashed by the compile caches
class FailsafeConfig:
  enabled: bool = True          # on by default in the closed loop; False = the paper's behaviour
  min_confidence: float = 0.3   # an action less probable than this (Policy.act's confidence) is a miss
  patience: int = 3             # n consecutive misses before holding
  hold_decisions: int = 2       # decisions holding still before the search starts
  spiral_pitch: float = 0.5     # rad of motor angle between consecutive spiral turns (< the 100 deg field of view)
  spiral_speed: float = 0.05    # rad of motor angle travelled along the spiral per decision

  def __post_init__(self):
    if self.patience < 1 or self.hold_decisions < 1:
      raise ValueError(f"FailsafeConfig: patience and hold_decisions must be >= 1, got {self.patience}, "
                       f"{self.hold_decisions}")
    if self.spiral_pitch <= 0 or self.spiral_speed <= 0:
      raise ValueError("FailsafeConfig: spiral_pitch and spiral_speed must be > 0")


@struct.dataclass
class FailsafeState:
  """One env's failsafe state (vmap `init` for a batch)."""
  mode: jax.Array      # () int32: TRACK / HOLD / SEARCH
  misses: jax.Array    # () int32 consecutive misses
  timer: jax.Array     # () int32 decisions spent in the current HOLD / SEARCH
  centre_2: jax.Array  # (2,) motor angles where the current search began


def init() -> FailsafeState:
  zero = jnp.asarray(0, jnp.int32)
  return FailsafeState(mode=zero, misses=zero, timer=zero, centre_2=jnp.zeros(2, jnp.float32))


def is_detection(valid: jax.Array, confidence: jax.Array, bbox_4: jax.Array | None, frame_hw: tuple[int, int],
                 min_confidence: float) -> jax.Array:
  """Not a miss: a parsed output, confident enough, and (with a box) a non-empty box centred inside the frame."""
  ok = valid & (confidence >= min_confidence)
  if bbox_4 is not None:
    h, w = frame_hw
    cx, cy = bbox_4[0] + 0.5 * bbox_4[2], bbox_4[1] + 0.5 * bbox_4[3]
    ok = ok & (bbox_4[2] > 0) & (bbox_4[3] > 0) & (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
  return ok


def spiral_point(cfg: FailsafeConfig, centre_2: jax.Array, s: jax.Array) -> jax.Array:
  """Motor angles (2,) of the spiral after s decisions: r = b phi with b = pitch / 2 pi, and arc length
  ~ b phi^2 / 2 = speed * s (constant speed along the spiral)."""
  b = cfg.spiral_pitch / (2.0 * math.pi)
  phi = jnp.sqrt(2.0 * cfg.spiral_speed * s.astype(jnp.float32) / b)
  return centre_2 + b * phi * jnp.stack([jnp.cos(phi), jnp.sin(phi)])


def spiral_action(cfg: FailsafeConfig, robot: rb.RobotConfig, centre_2: jax.Array, s: jax.Array,
                  theta_2: jax.Array) -> jax.Array:
  """The action index whose motor increment brings theta closest to the spiral's point s + 1 (within limits)."""
  goal = rb.clamp_theta(robot, spiral_point(cfg, centre_2, s + 1))
  nxt = rb.clamp_theta(robot, theta_2 + jnp.asarray(ACTIONS, jnp.float32) * jnp.asarray(robot.delta_theta))
  return jnp.argmin(jnp.sum((nxt - goal) ** 2, axis=-1)).astype(jnp.int32)


def step(cfg: FailsafeConfig, robot: rb.RobotConfig, fs: FailsafeState, detected: jax.Array,
         policy_action: jax.Array, theta_2: jax.Array, frozen: jax.Array) -> tuple[FailsafeState, jax.Array]:
  """One decision of one env: (new state, the action index to execute). `frozen` (a finished episode) keeps
  the state and passes the policy's action through."""
  misses = jnp.where(detected, 0, fs.misses + 1)
  lost = (fs.mode == TRACK) & (misses >= cfg.patience)
  recovered = (fs.mode != TRACK) & detected
  start_search = (fs.mode == HOLD) & ~detected & (fs.timer >= cfg.hold_decisions)
  mode = jnp.where(lost, HOLD, jnp.where(recovered, TRACK, jnp.where(start_search, SEARCH, fs.mode)))
  changed = mode != fs.mode
  timer = jnp.where(changed, 0, fs.timer)
  centre = jnp.where(start_search, theta_2, fs.centre_2)
  action = jnp.select([mode == TRACK, mode == HOLD],
                      [policy_action.astype(jnp.int32), jnp.int32(STOP)],
                      spiral_action(cfg, robot, centre, timer, theta_2))
  new = FailsafeState(mode=mode.astype(jnp.int32), misses=misses.astype(jnp.int32),
                      timer=(timer + (mode != TRACK)).astype(jnp.int32), centre_2=centre)
  new = jax.tree.map(lambda a, b: jnp.where(frozen, a, b), fs, new)
  return new, jnp.where(frozen, policy_action.astype(jnp.int32), action)


def counts(modes_t: np.ndarray) -> dict[str, float]:
  """Episode metrics from the per-decision modes (T,) (the mode each decision executed under)."""
  modes = np.concatenate([[TRACK], np.asarray(modes_t, np.int64)])
  prev, cur = modes[:-1], modes[1:]
  return {"holds": float(np.sum((cur == HOLD) & (prev != HOLD))),
          "searches": float(np.sum((cur == SEARCH) & (prev != SEARCH))),
          "recoveries": float(np.sum((cur == TRACK) & (prev != TRACK))),
          "failsafe_steps": float(np.mean(cur != TRACK)) if len(cur) else 0.0}
