"""Endoscope tracking environments (PP, AR, CC) in the MuJoCo Playground style.

`env.reset(key) -> State` and `env.step(state, action) -> State` act on ONE env and are pure and jittable; batch
them with `VmapWrapper` (and `AutoResetWrapper` for rollouts longer than an episode). One env step: the discrete
action adds (a1 dtheta1, a2 dtheta2) to the motor command (paper eq. 1; [0,0] holds), the command is clamped to the
motor limits and passed through the actuation model (`robot.actuate`), MJX integrates `robot.substeps` physics
steps, the tip camera pose comes from MJX, and the renderer draws the frame of the scene at the new time (tissue
motion) with exact GT boxes from its target masks.

`State.info` holds the labels and the task progress:
  theta (2,)           motor command (the paper's theta), within the motor limits
  boxes (K, 4), visible (K,), centroids (K, 2)   GT boxes [x, y, w, h] (top-left, pixels) from the render masks
  target ()            index of the tracked target (PP/AR 0; CC the next marker to visit, anticlockwise)
  target_uv (2,)       its centre: GT box centre when visible, else the projection of its 3D centre
  dist ()              |target_uv - image centre| in pixels; dist0 at reset
  in_fr ()             target visible with its box centre inside the focus region (FR); entered_fr: ever so far
  label (2,)           the paper's label of this frame (labeler: PP/AR quadrant or [0,0]; CC next-anticlockwise)
  label_target (), label_box (4,), label_ok ()   the labeled target, its box, and whether the frame is labelable
  cc_visited ()        CC: markers reached in anticlockwise order (CR = cc_visited / K, SR = full circle);
                       sequential tasks (`sim.general`): targets completed in order
  step (), time ()     env steps taken and simulated seconds
With `EnvConfig.render_frames=False` the renderer is skipped (fast oracle rollouts): boxes are the projected
centres [u, v, 0, 0] and `obs` is empty; training labels must come from rendered frames.

Tasks are registered by name: `make_env("pp", render={"height": 64, "width": 64})`; `register_task` adds more
(`sim.general` registers the general-scene tasks corl / fruit / hole as a subclass that overrides the scene,
renderer and task-progress hooks: `sample_scene`, `target_centres`, `render_scene`, `_progress_init/_step`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from mujoco import mjx

from endovla_jax.data import labels
from endovla_jax.data.prompts import ACTIONS
from endovla_jax.sim import render as R
from endovla_jax.sim import robot as rb
from endovla_jax.sim import scene as S

ACTIONS_A2 = np.asarray(ACTIONS, np.int32)  # (5, 2): index -> action vector; index 4 = [0, 0] (stop / hold)
STOP = 4
DEFAULT_MAX_STEPS = {"pp": 30, "ar": 30, "cc": 200}


class FrameGeometry:
  """Pixel geometry shared by env configs: needs `render`, `fr_radius` and `stop_eps` fields."""

  @property
  def frame_hw(self) -> tuple[int, int]:
    return self.render.height, self.render.width

  @property
  def fr_radius_px(self) -> float:
    return labels.fr_radius_px(self.frame_hw, labels.LabelConfig(fr_radius_400=self.fr_radius))

  @property
  def stop_eps_px(self) -> float:
    return labels.fr_radius_px(self.frame_hw, labels.LabelConfig(fr_radius_400=self.stop_eps))


@dataclasses.dataclass(frozen=True)
class EnvConfig(FrameGeometry):
  task: str = "pp"
  max_steps: int | None = None          # None: 30 for PP/AR, 200 for CC (paper 5.4)
  render: R.RenderConfig = R.RenderConfig()
  scene: S.SceneConfig = S.SceneConfig()
  robot: rb.RobotConfig = rb.RobotConfig()
  fr_radius: float = labels.LabelConfig.fr_radius_400  # px at 400x400 (20 sqrt 2); scaled by min(H, W) / 400
  stop_eps: float = 18.0                # oracle stop threshold (paper eq. 2), pixels at 400x400, scaled
  init_theta: float = 0.0               # reset motor angles uniform in +-init_theta * limit (0 = straight)
  render_frames: bool = True            # False: labels by projection only, no frame (fast oracle rollouts)
  lumen_margin: float = 0.002           # the tip camera must stay this far (m) inside the thinnest lumen

  def __post_init__(self):
    if self.task not in S.TASKS:
      raise ValueError(f"EnvConfig.task={self.task!r}; expected one of {S.TASKS}")

  @property
  def episode_steps(self) -> int:
    return self.max_steps if self.max_steps is not None else DEFAULT_MAX_STEPS[self.task]


@struct.dataclass
class State:
  """One env's state (a pytree). `obs` is the uint8 frame (H, W, 3) (empty without rendering)."""
  data: mjx.Data
  obs: jax.Array
  reward: jax.Array
  done: jax.Array
  metrics: dict[str, jax.Array]
  info: dict[str, Any]


def check_tip_in_lumen(robot: rb.RobotConfig, scene: S.SceneConfig, margin: float) -> None:
  """Raises if any reachable tip-camera position comes within `margin` of the wall of the thinnest lumen the
  scene config can sample (tissue motion's contraction included): the camera never passes through the wall."""
  tip_n3 = rb.tip_workspace(robot)
  shrink = 1.0 - scene.motion_amp
  worst = 0.0
  if scene.lumen == "stomach":
    for rx in (scene.stomach_radii_lo[0], scene.stomach_radii_hi[0]):
      for ry in (scene.stomach_radii_lo[1], scene.stomach_radii_hi[1]):
        for rz in (scene.stomach_radii_lo[2], scene.stomach_radii_hi[2]):
          for back in scene.stomach_back:
            radii = np.array([rx, ry, rz]) * shrink - margin
            centre = np.array([0.0, scene.motion_shift, rz - back])
            for sign in (1.0, -1.0):
              q = np.sum(((tip_n3 - centre * np.array([1, sign, 1])) / radii) ** 2, axis=-1)
              worst = max(worst, float(q.max()))
  else:
    rx = scene.colon_radius[0] * shrink - margin
    ry = scene.colon_radius[0] * scene.colon_ellipticity[0] * shrink - margin - scene.motion_shift
    worst = float(np.max((tip_n3[:, 0] / rx) ** 2 + (tip_n3[:, 1] / ry) ** 2))
  if worst >= 1.0:
    raise ValueError(f"the tip camera can leave the {scene.lumen} lumen (quadric value {worst:.2f} >= 1 with a "
                     f"{margin * 1e3:.1f} mm margin): reduce RobotConfig.motor_limit {robot.motor_limit} or the "
                     f"bending section length, or enlarge the lumen")


class EndoscopeEnv:
  """A tracking task in the MJX endoscope simulator (see the module docstring)."""

  def __init__(self, cfg: EnvConfig):
    check_tip_in_lumen(cfg.robot, cfg.scene, cfg.lumen_margin)
    self.cfg = cfg
    self.mj_model, self.model = rb.build_model(cfg.robot)
    self._data0 = mjx.make_data(self.model)
    self.num_targets = S.num_targets(cfg.task, cfg.scene.n_markers)

  @property
  def action_size(self) -> int:
    return len(ACTIONS)

  # ----------------------------------------------------------------------------------------------- dynamics

  def advance(self, info: dict[str, Any], data: mjx.Data, action: jax.Array):
    """Motor command update (eq. 1, clamped), actuation and physics for one env step: (theta, actuation, data)."""
    action_2 = self.action_vector(action)
    theta = rb.clamp_theta(self.cfg.robot, info["theta"] + rb.action_delta(self.cfg.robot, action_2))
    act, ctrl = rb.actuate(self.cfg.robot, info["actuation"], theta)
    return theta, act, rb.physics_step(self.cfg.robot, self.model, data, ctrl)

  @staticmethod
  def action_vector(action: jax.Array) -> jax.Array:
    """An action index in [0, 5) (prompts.ACTIONS order) or an action vector (2,) in {-1, 0, 1}^2 -> (2,) int32."""
    action = jnp.asarray(action)
    if action.shape == ():
      return jnp.asarray(ACTIONS_A2)[action]
    if action.shape != (2,):
      raise ValueError(f"action must be an index () or a vector (2,), got shape {action.shape}")
    return jnp.clip(jnp.round(action), -1, 1).astype(jnp.int32)

  # ---------------------------------------------------------------------- scene hooks (overridden per scene type)

  def sample_scene(self, key: jax.Array) -> S.Scene:
    return S.sample_scene(key, self.cfg.task, self.cfg.scene)

  def target_centres(self, scene: S.Scene, time: jax.Array) -> jax.Array:
    """World-frame centres (K, 3) of the targets at `time`."""
    return S.target_centres(S.scene_at_time(scene, time))

  def render_scene(self, scene: S.Scene, pos_3: jax.Array, rot_33: jax.Array, time: jax.Array,
                   key: jax.Array) -> R.RenderOut:
    return R.render(S.scene_at_time(scene, time), pos_3, rot_33, self.cfg.render, key)

  def project_targets(self, scene: S.Scene, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
    """Projected 3D target centres (K, 2) and whether each is in front of the camera (K,)."""
    pos, rot = rb.camera_pose(data)
    u, v, front = R.project_point(self.target_centres(scene, data.time), pos, rot, self.cfg.render)
    return jnp.stack([u, v], axis=-1), front

  # -------------------------------------------------------------------------------------------- observation

  def _observe(self, scene: S.Scene, data: mjx.Data, key: jax.Array):
    """Frame and per-target boxes at the data's time: (obs, boxes_k4, visible_k, centroids_k2, proj_k2, front_k)."""
    h, w = self.cfg.frame_hw
    proj, front = self.project_targets(scene, data)
    if self.cfg.render_frames:
      pos, rot = rb.camera_pose(data)
      out = self.render_scene(scene, pos, rot, data.time, key)
      return out.rgb_hw3, out.boxes_k4, out.visible_k, out.centroids_k2, proj, front
    inside = front & (proj[:, 0] >= 0) & (proj[:, 0] < w) & (proj[:, 1] >= 0) & (proj[:, 1] < h)
    boxes = jnp.concatenate([proj, jnp.zeros_like(proj)], axis=-1) * inside[:, None]
    return jnp.zeros((0, 0, 3), jnp.uint8), boxes, inside, proj * inside[:, None], proj, front

  def _label(self, boxes_k4: jax.Array, visible_k: jax.Array, target: jax.Array):
    """The paper's label of a frame: (action (2,), labeled target index, its box, labelable). CC labels the
    next-anticlockwise marker of the frame; the other tasks the tracked target (PP/AR: the only one)."""
    hw = self.cfg.frame_hw
    if self.cfg.task == "cc":
      target, box, action, valid = labels.cc_label_jnp(boxes_k4, visible_k, hw)
      return action, target, box, valid
    action = labels.action_for_box_jnp(boxes_k4[target], hw, self.cfg.fr_radius_px)
    return action, target, boxes_k4[target], visible_k[target]

  def _track(self, target: jax.Array, boxes, visible, proj, front):
    """Centre (2,), distance to the image centre and FR membership of target `target`."""
    h, w = self.cfg.frame_hw
    box_centre = boxes[target, :2] + 0.5 * boxes[target, 2:]
    uv = jnp.where(visible[target], box_centre, proj[target])
    dist = jnp.linalg.norm(uv - jnp.array([0.5 * w, 0.5 * h]))
    # A projection behind the camera is meaningless: count it as far away.
    dist = jnp.where(visible[target] | front[target], dist, jnp.float32(10.0 * w))
    return uv, dist, visible[target] & (dist < self.cfg.fr_radius_px)

  def _info(self, info: dict[str, Any], scene: S.Scene, data: mjx.Data, target: jax.Array, boxes, visible,
            centroids, proj, front) -> dict[str, Any]:
    uv, dist, in_fr = self._track(target, boxes, visible, proj, front)
    label, label_target, label_box, label_ok = self._label(boxes, visible, target)
    return {**info, "scene": scene, "boxes": boxes, "visible": visible, "centroids": centroids,
            "target": target, "target_uv": uv, "dist": dist, "in_fr": in_fr, "label": label,
            "label_target": label_target, "label_box": label_box, "label_ok": label_ok, "time": data.time}

  # ------------------------------------------------------------------------------------------------ reset/step

  def reset(self, key: jax.Array, scene: S.Scene | None = None) -> State:
    """A new episode; `scene` (e.g. a scripted one) replaces the scene sampled from the key."""
    k_scene, k_theta, k_render = jax.random.split(key, 3)
    if scene is None:
      scene = self.sample_scene(k_scene)
    theta, act, data = self._robot_at_rest(k_theta)
    obs, boxes, visible, centroids, proj, front = self._observe(scene, data, k_render)
    target, progress = self._progress_init(proj, front)
    info = {"theta": theta, "actuation": act, "step": jnp.asarray(0, jnp.int32), "key": k_render, **progress}
    info = self._info(info, scene, data, target, boxes, visible, centroids, proj, front)
    info["dist0"] = info["dist"]
    info["entered_fr"] = info["in_fr"]
    zero = jnp.asarray(0.0, jnp.float32)
    return State(data=data, obs=obs, reward=zero, done=jnp.asarray(False), metrics=self._metrics(info), info=info)

  def _robot_at_rest(self, k_theta: jax.Array):
    """(theta, actuation, data) of a reset: motors uniform in +-init_theta * limit, chain at equilibrium."""
    cfg = self.cfg
    limit = jnp.asarray(cfg.robot.motor_limit, jnp.float32)
    theta = cfg.init_theta * limit * jax.random.uniform(k_theta, (2,), jnp.float32, -1.0, 1.0)
    act, ctrl = rb.actuate(cfg.robot, rb.init_actuation(cfg.robot, theta), theta)
    # Start at the static equilibrium of the command: every hinge of an axis carries theta / n.
    n = cfg.robot.n_segments
    qpos = jnp.stack([jnp.full((n,), theta[1] / n), jnp.full((n,), theta[0] / n)], axis=-1).reshape(-1)
    # The camera pose of the equilibrium in closed form: no MJX in reset (MJX dominates compile time on CPU); the
    # first physics step recomputes every derived quantity from qpos.
    pos, rot = rb.equilibrium_pose(cfg.robot, theta)
    data = self._data0.replace(qpos=qpos, ctrl=ctrl, cam_xpos=pos[None],
                               cam_xmat=rot.reshape(self._data0.cam_xmat.shape))
    return theta, act, data

  def _progress_init(self, proj: jax.Array, front: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The first tracked target and the task-progress entries of `info` at reset."""
    if self.cfg.task == "cc":
      # The marker nearest the image centre is the current one; the next in index order (= anticlockwise in the
      # image, see scene.sample_scene) is the target.
      centre = jnp.array([0.5 * self.cfg.render.width, 0.5 * self.cfg.render.height])
      d = jnp.where(front, jnp.linalg.norm(proj - centre, axis=-1), jnp.inf)
      target = ((jnp.argmin(d) + 1) % self.num_targets).astype(jnp.int32)
    else:
      target = jnp.asarray(0, jnp.int32)
    return target, {"cc_visited": jnp.asarray(0, jnp.int32)}

  def _progress_step(self, info: dict[str, Any], boxes, visible, proj, front):
    """Task progress after a step: (target, progress entries of `info`, episode finished)."""
    target, visited = info["target"], info["cc_visited"]
    if self.cfg.task == "cc":
      # Reaching the target marker (its centre inside the FR) moves the target to the next one anticlockwise.
      reached = self._track(target, boxes, visible, proj, front)[2] & (visited < self.num_targets)
      visited = visited + reached
      target = jnp.where(reached, (target + 1) % self.num_targets, target)
      finished = visited >= self.num_targets
    else:
      finished = jnp.asarray(False)
    return target, {"cc_visited": visited}, finished

  def step(self, state: State, action: jax.Array) -> State:
    """One env step with an action index () or vector (2,)."""
    return self.finish_step(state, *self.advance(state.info, state.data, action))

  def finish_step(self, state: State, theta: jax.Array, act: rb.Actuation, data: mjx.Data) -> State:
    """The rest of `step` after `advance`: observe, label, track the task progress (lets a caller that already
    simulated candidate actions, like the oracle's look-ahead, reuse the chosen one)."""
    info = state.info
    key = jax.random.fold_in(info["key"], info["step"] + 1)
    obs, boxes, visible, centroids, proj, front = self._observe(info["scene"], data, key)
    target, progress, finished = self._progress_step(info, boxes, visible, proj, front)
    new = self._info({**info, "theta": theta, "actuation": act, "step": info["step"] + 1, **progress},
                     info["scene"], data, target, boxes, visible, centroids, proj, front)
    new["entered_fr"] = info["entered_fr"] | new["in_fr"]
    reward = (info["dist"] - new["dist"]) / self.cfg.fr_radius_px  # progress towards the FR, in FR radii
    done = (new["step"] >= self.cfg.episode_steps) | finished
    return State(data=data, obs=obs, reward=reward, done=done, metrics=self._metrics(new), info=new)

  def _metrics(self, info: dict[str, Any]) -> dict[str, jax.Array]:
    m = {"dist": info["dist"], "in_fr": info["in_fr"].astype(jnp.float32),
         "closer": (info["dist"] < info.get("dist0", info["dist"])).astype(jnp.float32)}
    if self.cfg.task == "cc":
      m["cc_completion"] = info["cc_visited"].astype(jnp.float32) / self.num_targets
    return m


# ----------------------------------------------------------------------------------------------------- wrappers

class VmapWrapper:
  """Batched reset/step: `reset(keys_b)` and `step(states_b, actions_b)`; other attributes pass through.

  `chunk` bounds memory for large batches of large frames: envs are vmapped `chunk` at a time and the chunks run
  sequentially (`lax.map` with `batch_size`).
  """

  def __init__(self, env, chunk: int | None = None):
    self.env, self.chunk = env, chunk

  def __getattr__(self, name):
    return getattr(self.env, name)

  def _map(self, fn, *xs):
    if self.chunk is None:
      return jax.vmap(fn)(*xs)
    b = jax.tree.leaves(xs)[0].shape[0]
    if b % self.chunk:
      raise ValueError(f"VmapWrapper: batch {b} is not a multiple of chunk {self.chunk}")
    # Chunks of vmapped envs in a sequential map (bounds memory); reshaped by hand, since lax.map's batch_size
    # fails on typed PRNG key arrays in jax 0.11.
    split = lambda x: x.reshape((b // self.chunk, self.chunk) + x.shape[1:])
    out = jax.lax.map(lambda x: jax.vmap(fn)(*x), jax.tree.map(split, xs))
    return jax.tree.map(lambda x: x.reshape((b,) + x.shape[2:]), out)

  def reset(self, keys_b: jax.Array) -> State:
    return self._map(self.env.reset, keys_b)

  def step(self, state_b: State, action_b: jax.Array) -> State:
    return self._map(self.env.step, state_b, action_b)


class AutoResetWrapper:
  """Per-env auto-reset: an env whose episode is done starts a fresh one (new scene) on its next step.

  Wrap the single env, then vmap (`VmapWrapper(AutoResetWrapper(env))`). The reset is computed every step and
  selected where done (a `where` under vmap), so it costs one extra reset (render included) per step.
  """

  def __init__(self, env):
    self.env = env

  def __getattr__(self, name):
    return getattr(self.env, name)

  def reset(self, key: jax.Array) -> State:
    state = self.env.reset(key)
    return state.replace(info={**state.info, "episode_key": key, "episode": jnp.asarray(0, jnp.int32)})

  def step(self, state: State, action: jax.Array) -> State:
    """The step after a done state returns a fresh episode (the done state itself is returned once, so its final
    info and metrics can be read)."""
    info = state.info
    inner = {k: v for k, v in info.items() if k not in ("episode_key", "episode")}
    stepped = self.env.step(state.replace(info=inner), action)
    fresh = self.env.reset(jax.random.fold_in(info["episode_key"], info["episode"] + 1))
    out = jax.tree.map(lambda a, b: jnp.where(state.done, a, b), fresh, stepped)
    episode = info["episode"] + state.done.astype(jnp.int32)
    return out.replace(info={**out.info, "episode_key": info["episode_key"], "episode": episode})


# ----------------------------------------------------------------------------------------------------- registry

_REGISTRY: dict[str, tuple[Callable[[EnvConfig], Any], EnvConfig]] = {}


def register_task(name: str, env_cls: Callable[[EnvConfig], Any], default_config: EnvConfig) -> None:
  """Registers a task: `make_env(name)` builds `env_cls(default_config with overrides)`."""
  _REGISTRY[name] = (env_cls, default_config)


def registered_tasks() -> tuple[str, ...]:
  return tuple(_REGISTRY)


def _override(cfg, overrides: dict[str, Any]):
  """dataclasses.replace with nested dicts for nested config dataclasses: `render={"height": 64}`."""
  fields = {f.name for f in dataclasses.fields(cfg)}
  updates = {}
  for name, value in overrides.items():
    if name not in fields:
      raise ValueError(f"{type(cfg).__name__} has no field {name!r}; fields: {sorted(fields)}")
    current = getattr(cfg, name)
    if isinstance(value, dict) and dataclasses.is_dataclass(current):
      value = _override(current, value)
    elif isinstance(current, tuple) and isinstance(value, list):
      value = tuple(value)
    updates[name] = value
  return dataclasses.replace(cfg, **updates)


def make_env(name: str, **overrides) -> EndoscopeEnv:
  """The registered task `name` with config overrides, e.g. `make_env("cc", render={"height": 64, "width": 64})`."""
  if name not in _REGISTRY:
    raise ValueError(f"unknown task {name!r}; registered: {registered_tasks()}")
  env_cls, cfg = _REGISTRY[name]
  return env_cls(_override(cfg, overrides))


for _task in S.TASKS:
  register_task(_task, EndoscopeEnv, EnvConfig(task=_task))
