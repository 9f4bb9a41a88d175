"""General-scene tasks (corl / fruit / hole, paper Table 4) and the closed-loop failsafe.

Env API (reset/step jit, no NaN) per task; the oracle completes the CORL and fruit sequences; the sequence logic
advances only after k consecutive steps in the FR (a scripted scene, checked against the rule applied to the
env's own per-step FR flags and against `closed_loop.sequence_success`); the failsafe's state machine on scripted
outputs, and a target placed just outside the view recovered by hold + spiral search with a pixel-threshold
detector standing in for the model; per-target prompts; Table 4 report and collection.

64x64 frames, 16 envs: one compiled (reset, policy step) per task, shared through module fixtures.
"""

import json
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from endovla_jax.data import labels as L
from endovla_jax.data.prompts import ACTION_INDEX, GENERAL_TARGET_NAMES
from endovla_jax.eval import closed_loop as CL
from endovla_jax.eval import failsafe as F
from endovla_jax.sim import env as E
from endovla_jax.sim import general as G
from endovla_jax.sim import policies as pol

HW = 64
N = 16
GIVEN, ORACLE = 0, 1
STOP, UR, LL = ACTION_INDEX[(0, 0)], ACTION_INDEX[(1, 1)], ACTION_INDEX[(-1, -1)]


@pytest.fixture(scope="module")
def envs():
  return {t: E.make_env(t, render={"height": HW, "width": HW}) for t in G.GENERAL_TASKS}


_FNS = {}


def _fns(env):
  """(reset(keys, scenes), step(states, mode, given) -> (states, actions), compile CPU s) per env, cached: a
  batched env step whose action is given or the oracle's (look-ahead over the 5 actions)."""
  if id(env) not in _FNS:
    def policy_step(state, mode, given):
      nexts = pol.lookahead(env, state)
      action = jnp.where(mode == GIVEN, given, pol.oracle_choice(env, state, nexts))
      return env.finish_step(state, *jax.tree.map(lambda x: x[action], nexts)), action

    reset = CL._reset_to(env)  # the closed loop's own (keys, scenes) reset: compiled once per env
    step = jax.jit(jax.vmap(policy_step))
    t0 = time.process_time()
    keys = jax.random.split(jax.random.key(0), N)
    state = reset(keys, jax.vmap(env.sample_scene)(keys))
    jax.block_until_ready(step(state, jnp.zeros(N, jnp.int32), jnp.zeros(N, jnp.int32)))
    _FNS[id(env)] = (reset, step, time.process_time() - t0)
  return _FNS[id(env)]


def _finite(state):
  leaves = [x for x in jax.tree.leaves(state) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)]
  return all(bool(jnp.all(jnp.isfinite(x))) for x in leaves)


def _marker_in_fr(info, fr_px):
  """(B, K) visible box centre inside the FR, from the GT boxes alone (numpy)."""
  boxes, vis = np.asarray(info["boxes"]), np.asarray(info["visible"])
  d = np.linalg.norm(boxes[..., :2] + 0.5 * boxes[..., 2:] - HW / 2, axis=-1)
  return vis & (d < fr_px)


@pytest.mark.parametrize("task", ["corl", "fruit"])
def test_reset_and_step_jit_without_nan(envs, task):
  env = envs[task]
  reset, step, compile_s = _fns(env)
  # Budget in CPU seconds of this process for reset + the oracle step on this 2-core CPU (the persistent
  # compilation cache of conftest makes reruns much faster).
  assert compile_s < 120.0, f"{task}: reset + step jit took {compile_s:.1f} CPU s"
  keys = jax.random.split(jax.random.key(1), N)
  state = reset(keys, jax.vmap(env.sample_scene)(keys))
  k = len(G.SEQUENCES[task])
  rng = np.random.default_rng(0)
  for _ in range(3):
    assert _finite(state)
    assert state.obs.shape == (N, HW, HW, 3) and state.obs.dtype == jnp.uint8
    assert state.info["boxes"].shape == (N, k, 4) and state.info["seq_success"].shape == (N, k)
    box, vis = np.asarray(state.info["boxes"]), np.asarray(state.info["visible"])
    assert np.all(box[vis][:, :2] >= 0) and np.all(box[vis][:, :2] + box[vis][:, 2:] <= HW)
    state, _ = step(state, jnp.zeros(N, jnp.int32), jnp.asarray(rng.integers(0, 5, N), jnp.int32))
  assert np.asarray(vis).mean() > 0.5  # the layouts are mostly in view


def test_hole_env_jits_without_nan(envs):
  """The closed loop's own jitted (reset, step) of the hole task (also used by the failsafe tests)."""
  env = envs["hole"]
  reset, step, _ = CL._policy_env_fns(env, 0, 0)
  state = reset(jax.random.split(jax.random.key(2), N))
  assert np.asarray(state.info["visible"][:, 0]).mean() > 0.8
  for a in (UR, LL, STOP):
    state = step(state, jnp.full(N, a, jnp.int32))
    assert _finite(state) and state.obs.shape == (N, HW, HW, 3)
  # Each frame shows the hole as dark pixels where its GT box is.
  dark = np.asarray(state.obs).max(-1) < 60
  for b in np.flatnonzero(np.asarray(state.info["visible"][:, 0])):
    x, y, w, h = np.asarray(state.info["boxes"][b, 0]).astype(int)
    assert dark[b, y:y + h, x:x + w].mean() > 0.4


@pytest.mark.parametrize("task", ["corl", "fruit"])
def test_oracle_completes_the_sequence(envs, task):
  """Paper eq. 2's oracle follows the whole sequence within 200 steps in >= 90% of 16 episodes; the env's
  per-target flags equal the rule applied to the GT boxes (`closed_loop.sequence_success`)."""
  env = envs[task]
  reset, step, _ = _fns(env)
  keys = jax.random.split(jax.random.key(3), N)
  state = reset(keys, jax.vmap(env.sample_scene)(keys))
  in_fr, done = [], np.zeros(N, bool)
  for _ in range(env.cfg.episode_steps):
    state, _ = step(state, jnp.full(N, ORACLE, jnp.int32), jnp.zeros(N, jnp.int32))
    # A finished env stops counting (the closed loop freezes it; here it keeps stepping).
    in_fr.append(_marker_in_fr(state.info, env.cfg.fr_radius_px) & ~done[:, None])
    done |= np.asarray(state.done)
    if done.all():
      break
  complete = np.asarray(state.info["seq_complete"])
  assert complete.mean() >= 0.9, complete.mean()
  assert np.all(np.asarray(state.info["cc_visited"])[complete] == len(G.SEQUENCES[task]))
  ref = np.stack([CL.sequence_success(np.stack(in_fr)[:, b], env.cfg.hold_steps) for b in range(N)])
  np.testing.assert_array_equal(np.asarray(state.info["seq_success"]), ref)


def test_sequence_advances_only_after_k_steps_in_fr(envs):
  """Scripted CORL scene: C inside the FR near its upper-right edge, the rest out of view. Hold k-1 steps, push
  C out of the FR, bring it back: the target switches to O exactly at the first step that completes
  k = hold_steps consecutive FR steps (the rule applied to the env's per-step FR flags), not before."""
  env = envs["corl"]
  reset, step, _ = _fns(env)
  k = env.cfg.hold_steps
  keys = jax.random.split(jax.random.key(4), N)
  boards = jax.vmap(env.sample_scene)(keys)
  # An untilted board (image right = t1, up = t2); C at 0.8 FR radii up-right of the image centre.
  dist = boards.origin_3[:, 2] - env.tip_z
  off = 0.8 * env.cfg.fr_radius_px / np.sqrt(2) / env.cfg.render.focal_px
  c = jnp.stack([dist * off, dist * off], -1)
  far = jnp.stack([jnp.full(N, 0.2 + 0.02 * i) for i in range(4)], -1)
  centres = jnp.concatenate([c[:, None], jnp.stack([far, far], -1)], axis=1)
  ones = jnp.ones((N, 1))
  boards = boards.replace(centres_k2=centres, angle_k=jnp.zeros_like(boards.angle_k),
                          normal_3=ones * jnp.array([0.0, 0.0, -1.0]), t1_3=ones * jnp.array([-1.0, 0.0, 0.0]),
                          t2_3=ones * jnp.array([0.0, 1.0, 0.0]))
  state = reset(keys, boards)
  assert np.all(np.asarray(state.info["in_fr"]))
  # Held k-1 steps; LL turns the view down-left, so C moves up-right, out of the FR; UR brings it back.
  plan = [STOP] * (k - 1) + [LL] + [UR] * 3 + [STOP] * (k + 1)
  targets, in_fr, success = [], [], []
  for a in plan:
    state, _ = step(state, jnp.zeros(N, jnp.int32), jnp.full(N, a, jnp.int32))
    targets.append(np.asarray(state.info["target"]))
    success.append(np.asarray(state.info["seq_success"][:, 0]))
    in_fr.append(_marker_in_fr(state.info, env.cfg.fr_radius_px)[:, 0])
  targets, in_fr, success = np.stack(targets), np.stack(in_fr), np.stack(success)
  for b in range(N):
    assert in_fr[:k - 1, b].all() and not in_fr[k - 1, b]  # held k-1 steps, then left the FR
    run, expected = 0, None
    for t, f in enumerate(in_fr[:, b]):
      run = run + 1 if f else 0
      if run >= k:
        expected = t
        break
    assert expected is not None and expected > k  # completed only after coming back
    np.testing.assert_array_equal(targets[:, b], np.where(np.arange(len(plan)) >= expected, 1, 0))
    np.testing.assert_array_equal(success[:, b], np.arange(len(plan)) >= expected)


def test_sequence_success_rule_on_hand_made_flags():
  """The rule on hand-made (T, K) FR flags: k consecutive steps complete the current target only."""
  f = np.array([[1, 0], [1, 0], [0, 1], [1, 1], [1, 1], [1, 1], [0, 1], [0, 1], [0, 1]], bool)
  np.testing.assert_array_equal(CL.sequence_success(f, 3), [True, True])   # t=3..5 for 0, then t=6..8 for 1
  np.testing.assert_array_equal(CL.sequence_success(f[:8], 3), [True, False])
  np.testing.assert_array_equal(CL.sequence_success(f, 1), [True, True])
  # Target 1's count starts the step after target 0 is done (its FR step at t=1 does not count).
  g = np.array([[1, 0], [1, 1], [0, 1], [1, 0], [0, 1]], bool)
  np.testing.assert_array_equal(CL.sequence_success(g, 2), [True, False])
  np.testing.assert_array_equal(CL.sequence_success(np.zeros((5, 4), bool), 1), [False] * 4)
  m = CL.episode_metrics("fruit", np.zeros(10), np.zeros(10, bool), [STOP] * 9,
                         np.concatenate([np.zeros((1, 4), bool), np.eye(4, dtype=bool).repeat(2, 0)], 0), 0, 4, 2)
  assert m["sr_full"] == 1.0 and m["sr_W"] == m["sr_B"] == 1.0 and m["completion"] == 1.0


# ------------------------------------------------------------------------------------------------- failsafe

def test_failsafe_holds_on_invalid_output_then_spirals(envs):
  """Invalid outputs: TRACK for patience-1 decisions, HOLD (action [0, 0]) for hold_decisions, then SEARCH with
  bending actions whose motor angles spiral outwards; without the failsafe the robot never moves."""
  env = envs["hole"]
  fs_cfg = F.FailsafeConfig(patience=3, hold_decisions=2)

  def invalid(frames, targets):
    b = frames.shape[0]
    return {"action_index": np.full(b, STOP, np.int32), "valid": np.zeros(b, bool), "bbox": None,
            "confidence": np.zeros(b, np.float32)}

  keys = jax.random.split(jax.random.key(5), N)
  traj = CL.rollout_policy(env, invalid, keys, 40, failsafe=fs_cfg)
  # Envs whose hole starts inside the FR complete (and freeze) while holding; follow one that does not.
  b = int(np.flatnonzero(~traj.done.any(axis=0))[0])
  modes = traj.failsafe_mode[:, b]
  np.testing.assert_array_equal(modes[:6], [F.TRACK, F.TRACK, F.HOLD, F.HOLD, F.SEARCH, F.SEARCH])
  assert np.all(modes[4:] == F.SEARCH)
  assert np.all(traj.actions[:4, b] == STOP) and np.mean(traj.actions[4:, b] != STOP) > 0.8
  m = CL.trajectory_metrics("hole", traj, 1, env.cfg.hold_steps)[b]
  assert m["holds"] == 1 and m["searches"] == 1 and m["recoveries"] == 0 and m["failsafe_steps"] == 38 / 40

  # The executed actions integrate (eq. 1) to motor angles that wind outwards around the start.
  d = np.asarray(env.cfg.robot.delta_theta)
  vec = np.asarray([[1, 1], [-1, 1], [-1, -1], [1, -1], [0, 0]])[traj.actions[:, b]]
  theta = np.cumsum(vec * d, axis=0)
  r = np.linalg.norm(theta, axis=1)
  assert r[-1] > r[15] > 0.05
  winding = np.unwrap(np.arctan2(theta[6:, 1], theta[6:, 0]))
  assert abs(winding[-1] - winding[0]) > np.pi  # goes round, not straight out

  off = CL.rollout_policy(env, invalid, keys, 10, failsafe=F.FailsafeConfig(enabled=False))
  assert off.failsafe_mode is None and np.all(off.actions == STOP)


def _dark_blob_detector(fr_px):
  """A stand-in for the model: the hole = the largest blob of dark (but not off-board black) pixels; its box and
  the paper's label of that box (numpy labeler), confidence 1; invalid where nothing dark is seen."""
  import cv2
  def act(frames, targets):
    frames = np.asarray(frames)
    b = frames.shape[0]
    out = {"action_index": np.full(b, STOP, np.int32), "valid": np.zeros(b, bool),
           "bbox": np.zeros((b, 4), np.int32), "confidence": np.ones(b, np.float32)}
    for i in range(b):
      mx = frames[i].max(-1)
      n, _, stats, _ = cv2.connectedComponentsWithStats(((mx > 10) & (mx < 50)).astype(np.uint8))
      if n > 1 and stats[1:, cv2.CC_STAT_AREA].max() >= 3:
        x, y, w, h, _ = stats[1 + np.argmax(stats[1:, cv2.CC_STAT_AREA])]
        box = [int(x), int(y), int(w), int(h)]
        out["bbox"][i], out["valid"][i] = box, True
        out["action_index"][i] = ACTION_INDEX[L.action_for_box(box, frames.shape[1:3], fr_px)]
    return out
  return act


def test_failsafe_recovers_a_target_just_outside_the_view(envs):
  """Scripted hole scenes: an untilted board 5 cm ahead, the hole just beyond the right edge of the straight
  camera's view. The detector sees nothing, so without the failsafe the robot stays put and fails; with it, it
  holds, spirals, re-detects the hole and centres it (the sequence completes)."""
  env = envs["hole"]
  keys = jax.random.split(jax.random.key(6), N)
  boards = jax.vmap(env.sample_scene)(keys)
  az = np.radians(np.linspace(-10.0, 10.0, N))
  ones = jnp.ones((N, 1))
  boards = boards.replace(origin_3=ones * jnp.array([0.0, 0.0, env.tip_z + 0.05]),
                          normal_3=ones * jnp.array([0.0, 0.0, -1.0]), t1_3=ones * jnp.array([-1.0, 0.0, 0.0]),
                          t2_3=ones * jnp.array([0.0, 1.0, 0.0]), size_k=jnp.full((N, 1), 0.008),
                          centres_k2=jnp.asarray(0.072 * np.stack([np.cos(az), np.sin(az)], -1)[:, None],
                                                 jnp.float32))
  state = CL._reset_to(env)(keys, boards)
  proj = np.asarray(jax.vmap(env.project_targets)(state.info["scene"], state.data)[0][:, 0])
  assert not np.asarray(state.info["visible"]).any() and np.all(proj[:, 0] > HW)  # just outside, to the right
  assert np.all(proj[:, 0] < 1.5 * HW)
  detector = _dark_blob_detector(env.cfg.fr_radius_px)
  off = CL.trajectory_metrics("hole", CL.rollout_policy(env, detector, keys, 40, scenes=boards,
                                                        failsafe=F.FailsafeConfig(enabled=False)), 1, 3)
  assert all(m["sr_full"] == 0.0 for m in off)
  on = CL.trajectory_metrics("hole", CL.rollout_policy(env, detector, keys, 120, scenes=boards,
                                                       failsafe=F.FailsafeConfig()), 1, env.cfg.hold_steps)
  for m in on:
    assert m["sr_full"] == 1.0, on
    assert m["holds"] >= 1 and m["searches"] >= 1 and m["recoveries"] >= 1


# ---------------------------------------------------------------------------------- prompts and reporting

def test_model_policy_names_each_envs_current_target():
  """ModelPolicy answers once per distinct target name and gives each env the rows of its own target."""
  from endovla_jax.policy import ActResult
  names = GENERAL_TARGET_NAMES["corl"]
  calls = []

  class FakePolicy:
    def act(self, frames, prompt_type, target_name):
      calls.append(target_name)
      i = names.index(target_name)
      b = frames.shape[0]
      action = np.tile(np.asarray([[1, 1], [-1, 1], [-1, -1], [1, -1], [0, 0]][i], np.int32), (b, 1))
      return ActResult(action=action, bbox=np.full((b, 4), i, np.int32), text=[""] * b,
                       confidence=np.full(b, 0.1 * (i + 1), np.float32), valid=np.ones(b, bool))

  actor = CL.ModelPolicy(FakePolicy(), "ib", names)
  out = actor.act(np.zeros((5, 8, 8, 3), np.uint8), np.array([4, 0, 2, 0, 4]))
  assert sorted(calls) == sorted(["letter C", "letter R", "star icon"])
  np.testing.assert_array_equal(out["action_index"], [4, 0, 2, 0, 4])
  np.testing.assert_array_equal(out["bbox"][:, 0], [4, 0, 2, 0, 4])
  np.testing.assert_allclose(out["confidence"], [0.5, 0.1, 0.3, 0.1, 0.5])


def test_table4_report_and_collect(tmp_path):
  from endovla_jax.eval import report
  from endovla_jax.train import collect
  per = {"corl": {"sr_full": 0.5, "sr_C": 1.0, "sr_O": 0.7, "sr_R": 0.6, "sr_L": 0.6, "sr_Icon": 0.8},
         "fruit": {"sr_full": 1.0, "sr_W": 1.0, "sr_A": 1.0, "sr_P": 1.0, "sr_B": 1.0}, "hole": {"sr_full": 0.9}}
  md = report.table4_markdown({"SFT+RFT": per})
  header, _, row = md.strip().splitlines()
  assert header.split(" | ")[1:4] == ["CORL Full", "C_FR", "O_FR"] and "Fruit Full" in header
  assert row == "| SFT+RFT | 50.0 | 100.0 | 70.0 | 60.0 | 60.0 | 80.0 | 100.0 | 100.0 | 100.0 | 100.0 | 100.0 | 90.0 |"
  # Row names: an RFT run started from an SFT run is the paper's SFT + RFT.
  assert [collect.phase_row(c) for c in ({"phase": "sft"}, {"phase": "rft"}, {"phase": "rft", "init_from": "r"},
                                          {"phase": "dft"})] == ["SFT", "RFT", "SFT + RFT", "SFT + RFT"]
  # An evaluation sweep: two runs of one dft checkpoint (failsafe on / off), on two tasks.
  ckpt = tmp_path / "dft_run"
  ckpt.mkdir()
  (ckpt / "config.yaml").write_text("phase: dft\n")
  for i, (task, on) in enumerate([("corl", True), ("hole", False)]):
    run = tmp_path / "sweep" / str(i)
    run.mkdir(parents=True)
    (run / "config.yaml").write_text(f"checkpoint: {ckpt}\ntask: {task}\n")
    (run / "metrics.json").write_text(json.dumps({"closed_loop": {"model": {task: per[task]}},
                                                  "failsafe": {"model": {"enabled": on}}}))
  assert collect.main([str(tmp_path / "sweep"), "--table", "table4"]) == 0
  lines = (tmp_path / "sweep" / "table4.md").read_text().strip().splitlines()
  assert lines[2].startswith("| SFT + RFT | - |") and lines[2].endswith("| 90.0 |")
  assert lines[3].startswith("| SFT + RFT (failsafe) | 50.0 | 100.0 |") and lines[3].endswith("| - |")


def test_evaluate_app_on_a_general_task(tmp_path):
  """`evaluate` with task=hole and the random policy: Table 4 layout, per-target keys in metrics.json."""
  from endovla_jax import evaluate
  cfg = evaluate.EvaluateConfig(policy="random", baselines=[], task="hole", episodes=2, max_steps=4,
                                render_size=HW, videos=1)
  evaluate.run(cfg, tmp_path)
  m = json.loads((tmp_path / "metrics.json").read_text())["closed_loop"]["random"]["hole"]
  assert m["episodes"] == 2 and 0.0 <= m["sr_full"] <= 1.0 and "sr_Hole" in m
  assert (tmp_path / "table.md").read_text().startswith("| Model | CORL Full |")
  assert len(list((tmp_path / "videos").glob("hole_random_*.mp4"))) == 1
