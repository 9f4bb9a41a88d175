"""Closed-loop evaluation in the simulator (paper section 5.4), batched over many envs.

A rollout runs B envs for `decisions` policy decisions: frame -> policy -> action -> motor increments -> MJX step ->
render. Policies without a model (oracle, random) run the whole episode batch in one jitted `lax.scan`; a model
policy runs a host loop over decisions with the jitted sampler and the jitted batched env step, arrays staying on
device except the few bytes of parsed output.

Control-rate realism (`latency_steps` d > 0): the policy sees the frame of decision t, and its action is applied
only after d env steps during which the robot holds and the scene keeps moving (tissue motion), as when a slow
policy "thinks" while the video runs. With the env's step duration dt, a policy of f Hz has d = round(1/(f dt)) - 1.

A model policy's loop can run through the failsafe (`eval.failsafe`: hold, then spiral search, when the output is
invalid / unconfident / off-frame), and sequential tasks name each env's current target in the prompt.

Metrics (per episode, from the trajectory arrays; `episode_metrics`):
  PP/AR  sr_c: the target ends closer to the FR centre than it started; sr_r: the target centre entered the FR;
         steps_to_fr (NaN when never), final_dist (px; summaries add its median)
  CC     cr: markers visited in anticlockwise order / K; sr: the full circle
  corl / fruit / hole (paper Table 4)  sr_<T> per target T of `general.SEQUENCES` (held in the FR for hold_steps
         steps, in order), sr_full: the whole sequence, completion: targets done / K
  all    flip_rate: fraction of consecutive bending actions that reverse an axis (oscillation)
  failsafe (model policy with it on)  holds, searches, recoveries, failsafe_steps (fraction of decisions)
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from endovla_jax import sharding
from endovla_jax.data.prompts import ACTIONS
from endovla_jax.eval import failsafe as F
from endovla_jax.sim import env as E
from endovla_jax.sim import general as G
from endovla_jax.sim import policies as pol

ACTIONS_A2 = np.asarray(ACTIONS, np.int32)
STOP = E.STOP


@dataclasses.dataclass
class Trajectory:
  """Host arrays of a batched rollout, time-major: index 0 is the reset state; actions[t] led from t to t+1."""
  dist: np.ndarray        # (T+1, B) target distance to the FR centre, px
  in_fr: np.ndarray       # (T+1, B) bool
  done: np.ndarray        # (T+1, B) bool (episode over at or before t)
  actions: np.ndarray     # (T, B) action index
  cc_visited: np.ndarray  # (T+1, B) markers visited, as the env counts them (0 for PP/AR)
  marker_in_fr: np.ndarray  # (T+1, B, K) bool: each target/marker's visible box centre is inside the FR
  target0: np.ndarray     # (B,) the first CC target (the marker after the centre-most one, anticlockwise)
  valid: np.ndarray       # (T, B) the policy's output parsed (True for oracle/random)
  frames: np.ndarray | None = None        # (T+1, V, H, W, 3) uint8 of the first V envs, for videos
  gt_boxes: np.ndarray | None = None      # (T+1, V, 4) tracked target's GT box
  pred_boxes: np.ndarray | None = None    # (T, V, 4) predicted boxes (I_b), else None
  failsafe_mode: np.ndarray | None = None  # (T, B) the failsafe mode each decision ran under (model policy)


def flip_rate(actions_t: np.ndarray) -> float:
  """Fraction of consecutive pairs of bending actions (stop excluded) whose second reverses an axis of the first."""
  a = ACTIONS_A2[np.asarray(actions_t, np.int64)]
  bend = np.asarray(actions_t) != STOP
  pairs = bend[1:] & bend[:-1]
  if not pairs.any():
    return 0.0
  reverse = np.any(a[1:] * a[:-1] < 0, axis=-1)
  return float((reverse & pairs).sum() / pairs.sum())


def cc_visits(marker_in_fr_tk, first_target: int, num_markers: int) -> int:
  """Markers visited in anticlockwise order, from per-step FR membership (T+1, K): the target counts when its
  centre is in the FR, then the next marker anticlockwise becomes the target (at most one per step); markers
  reached in any other order (e.g. clockwise) do not count."""
  target, visited = int(first_target), 0
  for in_fr_k in np.asarray(marker_in_fr_tk, bool):
    if visited >= num_markers:
      break
    if in_fr_k[target]:
      visited += 1
      target = (target + 1) % num_markers
  return visited


def sequence_success(marker_in_fr_tk, hold_steps: int) -> np.ndarray:
  """Per-target success (K,) of a sequential task from per-step FR membership (T, K) of the steps after the
  reset: the current target (0 first) is done once it has been in the FR for `hold_steps` consecutive steps,
  then the next one becomes current and its count starts at the following step."""
  in_fr = np.asarray(marker_in_fr_tk, bool)
  done = np.zeros(in_fr.shape[1], bool)
  target, run = 0, 0
  for in_fr_k in in_fr:
    if target >= len(done):
      break
    run = run + 1 if in_fr_k[target] else 0
    if run >= hold_steps:
      done[target], target, run = True, target + 1, 0
  return done


def episode_metrics(task: str, dist_t: np.ndarray, in_fr_t: np.ndarray, actions_t: np.ndarray,
                    marker_in_fr_tk: np.ndarray | None = None, first_target: int = 0,
                    num_markers: int | None = None, hold_steps: int | None = None) -> dict[str, float]:
  """Metrics of ONE episode from its arrays, already cut at its end: dist_t, in_fr_t (and for CC and the
  sequential tasks marker_in_fr_tk, (T+1, K)) of length T+1 (reset state first), actions_t of length T."""
  dist_t, in_fr_t = np.asarray(dist_t, np.float64), np.asarray(in_fr_t, bool)
  out = {"final_dist": float(dist_t[-1]), "flip_rate": flip_rate(actions_t), "steps": float(len(actions_t))}
  hit = np.flatnonzero(in_fr_t)
  out["steps_to_fr"] = float(hit[0]) if len(hit) else float("nan")
  if task in G.SEQUENCES:
    if marker_in_fr_tk is None or not hold_steps:
      raise ValueError(f"{task} metrics need marker_in_fr_tk and hold_steps")
    done = sequence_success(np.asarray(marker_in_fr_tk)[1:], hold_steps)
    out.update({f"sr_{name}": float(d) for name, d in zip(G.SEQUENCES[task], done)})
    out["sr_full"] = float(done.all())
    out["completion"] = float(done.mean())
  elif task == "cc":
    if marker_in_fr_tk is None or not num_markers:
      raise ValueError("CC metrics need marker_in_fr_tk and num_markers")
    visited = float(cc_visits(marker_in_fr_tk, first_target, num_markers))
    out["cr"] = min(visited, num_markers) / num_markers
    out["sr"] = float(visited >= num_markers)
  else:
    out["sr_c"] = float(dist_t[-1] < dist_t[0])
    out["sr_r"] = float(in_fr_t.any())
  return out


def trajectory_metrics(task: str, traj: Trajectory, num_markers: int,
                       hold_steps: int | None = None) -> list[dict[str, float]]:
  """Per-episode metrics of every env of a batched rollout (each cut at its first done step); `hold_steps`: the
  sequential tasks' k (`GeneralEnvConfig.hold_steps`)."""
  t_max = traj.actions.shape[0]
  rows = []
  for b in range(traj.dist.shape[1]):
    done = np.flatnonzero(traj.done[1:, b])
    end = int(done[0]) + 1 if len(done) else t_max
    m = episode_metrics(task, traj.dist[:end + 1, b], traj.in_fr[:end + 1, b], traj.actions[:end, b],
                        traj.marker_in_fr[:end + 1, b], int(traj.target0[b]), num_markers, hold_steps)
    m["format_valid"] = float(np.mean(traj.valid[:end, b])) if end else 1.0
    if traj.failsafe_mode is not None:
      m.update(F.counts(traj.failsafe_mode[:end, b]))
    rows.append(m)
  return rows


def summarize(rows: list[dict[str, float]]) -> dict[str, float]:
  """Means over episodes (NaN-aware for steps_to_fr), plus the episode count and `final_dist_median`: a target
  that ends near the camera plane projects thousands of px off-frame (general scenes), which swamps the mean."""
  keys = rows[0].keys()
  out = {k: float(np.nanmean([r[k] for r in rows])) if not all(np.isnan(r[k]) for r in rows) else float("nan")
         for k in keys}
  out["final_dist_median"] = float(np.median([r["final_dist"] for r in rows]))
  out["episodes"] = len(rows)
  return out


# ------------------------------------------------------------------------------------------------- rollouts

def _record(state: E.State, n_video: int, fr_radius_px: float, frame_hw: tuple[int, int]):
  info = state.info
  target = info["target"]
  gt = jnp.take_along_axis(info["boxes"], target[:, None, None].astype(jnp.int32), axis=1)[:, 0]
  # Which targets have their (visible) box centre inside the FR, from the GT boxes alone (independent of the
  # env's own progress counter, so the metric can be checked against it).
  centre = jnp.array([0.5 * frame_hw[1], 0.5 * frame_hw[0]])
  d = jnp.linalg.norm(info["boxes"][..., :2] + 0.5 * info["boxes"][..., 2:] - centre, axis=-1)
  marker = info["visible"] & (d < fr_radius_px)
  rec = {"dist": info["dist"], "in_fr": info["in_fr"], "done": state.done, "cc_visited": info["cc_visited"],
         "marker_in_fr": marker, "target": target}
  if n_video:
    rec["frames"] = state.obs[:n_video]
    rec["gt_boxes"] = gt[:n_video]
  return rec


def _held(env, state, d: int):
  """d env steps holding position (the policy is still thinking); done episodes stay done."""
  hold = jnp.full(state.done.shape, STOP, jnp.int32)

  def body(s, _):
    nxt = env.step(s, hold)
    return jax.tree.map(lambda a, b: jnp.where(_bcast(s.done, a), a, b), s, nxt), None

  return jax.lax.scan(body, state, None, length=d)[0] if d > 0 else state


def _bcast(done_b, x):
  return done_b.reshape(done_b.shape + (1,) * (x.ndim - done_b.ndim))


def _env_step(env, state, actions_b, latency_steps: int):
  """One decision: (latency hold steps, then) the action; a finished episode is frozen at its final state."""
  state = _held(env, state, latency_steps)
  nxt = env.step(state, actions_b)
  return jax.tree.map(lambda a, b: jnp.where(_bcast(state.done, a), a, b), state, nxt)


def rollout_baseline(env: E.EndoscopeEnv, policy: str, keys_b: jax.Array, decisions: int, *,
                     latency_steps: int = 0, n_video: int = 0, seed: int = 0,
                     plan: sharding.ShardingPlan | None = None) -> Trajectory:
  """Oracle (paper eq. 2) or random policy over a batch of episodes, one jitted scan (compiled once per env,
  policy and settings; later calls with the same batch shape reuse it). With a `plan`, the envs are split over
  the mesh's batch axes (data x fsdp; replicated when B does not divide them)."""
  if policy not in ("oracle", "random"):
    raise ValueError(f"unknown baseline policy {policy!r}; expected 'oracle' or 'random'")
  run = _baseline_fn(env, policy, decisions, latency_steps, n_video, plan)
  keys_b = keys_b if plan is None else plan.put_leading(keys_b)
  actions, rec0, recs = jax.device_get(run(keys_b, jax.random.key(seed)))
  return _trajectory(actions, rec0, recs, np.ones(actions.shape, bool), None)


@functools.cache
def _baseline_fn(env: E.EndoscopeEnv, policy: str, decisions: int, latency_steps: int, n_video: int,
                 plan: sharding.ShardingPlan | None = None):
  venv = E.VmapWrapper(env)
  record = lambda s: _record(s, n_video, env.cfg.fr_radius_px, env.cfg.frame_hw)

  def run(keys_b, key):
    s0 = sharding.constrain_leading(venv.reset(keys_b))  # env rows split over the mesh (no-op without a plan)

    def body(s, k):
      if policy == "oracle":
        a = jax.vmap(lambda st: pol.oracle_action(env, st))(s)
      else:
        a = jax.vmap(pol.random_action)(jax.random.split(k, keys_b.shape[0]))
      nxt = sharding.constrain_leading(_env_step(venv, s, a, latency_steps))
      return nxt, (a, record(nxt))

    _, (actions, recs) = jax.lax.scan(body, s0, jax.random.split(key, decisions))
    return actions, record(s0), recs

  return jax.jit(sharding.with_plan(run, plan))


def _trajectory(actions, rec0, recs, valid, pred_boxes) -> Trajectory:
  stack = {k: np.concatenate([np.asarray(rec0[k])[None], np.asarray(recs[k])], 0) for k in rec0}
  return Trajectory(dist=stack["dist"], in_fr=stack["in_fr"], done=stack["done"], actions=np.asarray(actions),
                    cc_visited=stack["cc_visited"], marker_in_fr=stack["marker_in_fr"],
                    target0=np.asarray(rec0["target"]), valid=valid, frames=stack.get("frames"),
                    gt_boxes=stack.get("gt_boxes"), pred_boxes=pred_boxes)


def rollout_policy(env: E.EndoscopeEnv, act: Callable[[jax.Array, np.ndarray], dict[str, np.ndarray]],
                   keys_b: jax.Array, decisions: int, *, latency_steps: int = 0, n_video: int = 0,
                   failsafe: F.FailsafeConfig | None = None, scenes=None,
                   plan: sharding.ShardingPlan | None = None) -> Trajectory:
  """A model policy in the loop: `act(frames_bhw3, targets_b) -> {"action_index" (B,), "valid" (B,), "bbox"
  (B, 4) or None, "confidence" (B,) (optional, default 1)}` (e.g. `ModelPolicy.act`; `targets_b` is each env's
  current target index, for prompts that name it), the env batch stepped by one jitted function per decision.
  With an enabled `failsafe` its state machine (one jitted batched step) picks the executed actions. `scenes` (a
  batch of the env's scenes, e.g. scripted ones; no `plan`) replaces the scenes sampled from the keys. With a
  `plan`, the env batch is split over the mesh's batch axes (give the policy's sampler the same plan)."""
  reset, step, record = _policy_env_fns(env, latency_steps, n_video, plan)
  keys_b = keys_b if plan is None else plan.put_leading(keys_b)
  use_fs = failsafe is not None and failsafe.enabled
  state = reset(keys_b) if scenes is None else _reset_to(env)(keys_b, scenes)
  fs = jax.vmap(lambda _: F.init())(jnp.arange(keys_b.shape[0])) if use_fs else None
  rec0 = jax.device_get(record(state))
  actions, recs, valids, boxes, modes = [], [], [], [], []
  for _ in range(decisions):
    out = act(state.obs, np.asarray(state.info["target"]))
    a = jnp.asarray(out["action_index"], jnp.int32)
    if use_fs:
      conf = out.get("confidence")
      conf = np.ones(a.shape, np.float32) if conf is None else np.asarray(conf, np.float32)
      fs_step = _failsafe_fn(env, failsafe, out.get("bbox") is not None)
      fs, a = fs_step(fs, np.asarray(out["valid"], bool), conf, out.get("bbox"), a, state.info["theta"],
                      state.done)
      modes.append(np.asarray(fs.mode))
    state = step(state, a)
    actions.append(np.asarray(a))
    valids.append(np.asarray(out["valid"], bool))
    if out.get("bbox") is not None and n_video:
      boxes.append(np.asarray(out["bbox"])[:n_video])
    recs.append(jax.device_get(record(state)))
    if bool(np.all(recs[-1]["done"])):
      break
  recs = {k: np.stack([r[k] for r in recs]) for k in rec0}
  traj = _trajectory(np.stack(actions), rec0, recs, np.stack(valids), np.stack(boxes) if boxes else None)
  return dataclasses.replace(traj, failsafe_mode=np.stack(modes) if modes else None)


@functools.cache
def _reset_to(env: E.EndoscopeEnv):
  """Jitted batched reset into given scenes: (keys_b, scenes_b) -> states."""
  return jax.jit(jax.vmap(env.reset))


@functools.cache
def _failsafe_fn(env: E.EndoscopeEnv, cfg: F.FailsafeConfig, has_box: bool):
  """Jitted batched failsafe decision: (state_b, valid_b, confidence_b, bbox_b4 | None, policy action_b,
  theta_b2, done_b) -> (state_b, executed action_b)."""
  hw, robot = env.cfg.frame_hw, env.cfg.robot

  def one(fs, valid, conf, bbox, action, theta, done):
    detected = F.is_detection(valid, conf, bbox if has_box else None, hw, cfg.min_confidence)
    return F.step(cfg, robot, fs, detected, action, theta, done)

  fn = jax.jit(jax.vmap(one))
  if has_box:
    return lambda fs, v, c, bbox, a, th, d: fn(fs, v, c, jnp.asarray(bbox, jnp.float32), a, th, d)
  return lambda fs, v, c, _, a, th, d: fn(fs, v, c, jnp.zeros((len(v), 4), jnp.float32), a, th, d)


@functools.cache
def _policy_env_fns(env: E.EndoscopeEnv, latency_steps: int, n_video: int,
                    plan: sharding.ShardingPlan | None = None):
  """Jitted (reset, decision step, record) of a batched env, compiled once per env and settings (and plan)."""
  venv = E.VmapWrapper(env)
  rows = lambda f: jax.jit(sharding.with_plan(lambda *a: sharding.constrain_leading(f(*a)), plan))
  return (rows(venv.reset), rows(lambda s, a: _env_step(venv, s, a, latency_steps)),
          jax.jit(lambda s: _record(s, n_video, env.cfg.fr_radius_px, env.cfg.frame_hw)))


class ModelPolicy:
  """A `endovla_jax.policy.Policy` as a closed-loop actor: frames -> action indices for one prompt type.

  `target_name`: one name for every env, or one per target index (sequential tasks: the prompt names each env's
  current target; the batch is answered once per distinct name present, all rows at a time so the compiled
  sampler's batch shape never changes, and each env takes the rows of its own name)."""

  def __init__(self, policy, prompt_type: str, target_name: str | Sequence[str]):
    self.policy, self.prompt_type = policy, prompt_type
    self.names = (target_name,) if isinstance(target_name, str) else tuple(target_name)
    self._index = {tuple(a): i for i, a in enumerate(ACTIONS)}

  def act(self, frames_bhw3, targets_b: np.ndarray | None = None) -> dict[str, Any]:
    b = frames_bhw3.shape[0]
    names_b = np.zeros(b, np.int64) if len(self.names) == 1 or targets_b is None else np.asarray(targets_b)
    out: dict[str, Any] = {}
    for n in np.unique(names_b):
      r = self.policy.act(frames_bhw3, self.prompt_type, self.names[int(n)])
      idx = np.asarray([self._index.get(tuple(int(v) for v in a), STOP) for a in r.action], np.int32)
      rows = {"action_index": idx, "valid": r.valid, "bbox": r.bbox, "confidence": r.confidence}
      sel = names_b == n
      for k, v in rows.items():
        if v is not None:
          out[k] = np.where(sel.reshape((-1,) + (1,) * (v.ndim - 1)), v, out[k]) if k in out else v
        else:
          out[k] = None
    return out
