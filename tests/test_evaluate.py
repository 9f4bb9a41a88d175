"""Closed-loop evaluation: metric functions on hand-made trajectories, oracle vs random in the simulator, batched
rollouts equal one-env-at-a-time loops, and the evaluation app end to end on a tiny trained checkpoint."""

import json
import math

import jax
import numpy as np
import pytest

from endovla_jax.eval import closed_loop as CL
from endovla_jax.sim import env as E
from endovla_jax.sim import policies as pol

RES = {"height": 64, "width": 64}
UR, UL, LL, LR, STOP = range(5)


def test_pp_metrics_on_hand_made_trajectories():
  closer = CL.episode_metrics("pp", [50, 40, 30, 35], [False] * 4, [UR, UR, LL])
  assert closer["sr_c"] == 1.0 and closer["sr_r"] == 0.0 and math.isnan(closer["steps_to_fr"])
  enters = CL.episode_metrics("pp", [50, 30, 10, 60], [False, False, True, False], [UR, UR, LL])
  assert enters["sr_r"] == 1.0 and enters["steps_to_fr"] == 2.0 and enters["sr_c"] == 0.0
  assert enters["final_dist"] == 60.0
  # UR then LL reverses both axes, LL then LR reverses a1; stops are not bending actions.
  assert CL.flip_rate([UR, LL, LR, STOP, UR]) == pytest.approx(2 / 2)
  assert CL.flip_rate([UR, UR, UL]) == pytest.approx(1 / 2)
  assert CL.flip_rate([STOP, STOP]) == 0.0


def test_summary_means_and_the_median_final_distance():
  """An episode ending near the camera plane (a huge projected distance) moves the mean, not the median."""
  rows = [CL.episode_metrics("pp", [50, d], [False, d < 28], [UR]) for d in (10.0, 20.0, 30.0, 40.0, 5000.0)]
  s = CL.summarize(rows)
  assert s["final_dist"] == pytest.approx(np.mean([10, 20, 30, 40, 5000]))
  assert s["final_dist_median"] == 30.0 and s["episodes"] == 5
  assert s["sr_r"] == pytest.approx(2 / 5) and s["steps_to_fr"] == 1.0  # NaN-aware: only the two that entered


def _in_fr(seq, k=8):
  """Per-step FR membership (T, K) from the index of the one marker in the FR at each step (-1: none)."""
  return np.stack([np.arange(k) == m for m in seq])


def test_cc_metrics_full_partial_and_clockwise():
  k = 8
  full = [-1, 3, 3, 4, 5, -1, 6, 7, 0, 1, 2]   # every marker once, anticlockwise from target 3
  m = CL.episode_metrics("cc", np.zeros(len(full)), np.zeros(len(full), bool), [UR] * (len(full) - 1), _in_fr(full),
                         3, k)
  assert m["cr"] == 1.0 and m["sr"] == 1.0
  partial = [-1, 3, 4, 5, -1]
  m = CL.episode_metrics("cc", np.zeros(5), np.zeros(5, bool), [UR] * 4, _in_fr(partial), 3, k)
  assert m["cr"] == pytest.approx(3 / 8) and m["sr"] == 0.0
  clockwise = [3, 2, 1, 0, 7, 6, 5]  # the first counts (it is the target), then the wrong way round
  m = CL.episode_metrics("cc", np.zeros(7), np.zeros(7, bool), [UR] * 6, _in_fr(clockwise), 3, k)
  assert m["cr"] == pytest.approx(1 / 8) and m["sr"] == 0.0
  assert CL.cc_visits(_in_fr([2, 1, 0, 7]), 3, k) == 0
  # Two markers in the FR at once: the target among them counts.
  both = _in_fr([3, 4]) | _in_fr([4, 3])
  assert CL.cc_visits(both, 3, k) == 2


@pytest.fixture(scope="module")
def envs():
  return {t: E.make_env(t, render=RES) for t in ("pp", "ar", "cc")}


@pytest.mark.parametrize("task,n", [("pp", 32), ("ar", 32), ("cc", 8)])
def test_oracle_succeeds_and_random_is_far_below(envs, task, n):
  env = envs[task]
  keys = jax.random.split(jax.random.key(1), n)
  rows = {p: CL.summarize(CL.trajectory_metrics(task, CL.rollout_baseline(env, p, keys, env.cfg.episode_steps),
                                                env.num_targets)) for p in ("oracle", "random")}
  key = "cr" if task == "cc" else "sr_r"
  assert rows["oracle"][key] >= (0.9 if task == "cc" else 0.95), rows
  assert rows["random"][key] <= rows["oracle"][key] - 0.3, rows


def test_cc_metric_agrees_with_the_env_counter(envs):
  env = envs["cc"]
  traj = CL.rollout_baseline(env, "oracle", jax.random.split(jax.random.key(2), 4), env.cfg.episode_steps)
  for b in range(4):
    done = np.flatnonzero(traj.done[1:, b])
    end = int(done[0]) + 1 if len(done) else traj.actions.shape[0]
    assert CL.cc_visits(traj.marker_in_fr[:end + 1, b], traj.target0[b], env.num_targets) == \
        traj.cc_visited[end, b]


def test_batched_rollout_equals_one_env_at_a_time(envs):
  env = envs["pp"]
  seeds = [3, 4, 5]
  keys = jax.vmap(jax.random.key)(np.asarray(seeds))
  batched = CL.trajectory_metrics("pp", CL.rollout_baseline(env, "oracle", keys, 12), env.num_targets)
  reset, step = jax.jit(env.reset), jax.jit(env.step)
  oracle = jax.jit(lambda s: pol.oracle_action(env, s))
  for s_i, seed in enumerate(seeds):
    state = reset(jax.random.key(seed))
    dist, in_fr, actions = [float(state.info["dist"])], [bool(state.info["in_fr"])], []
    for _ in range(12):
      a = oracle(state)
      state = step(state, a)
      actions.append(int(a))
      dist.append(float(state.info["dist"]))
      in_fr.append(bool(state.info["in_fr"]))
      if bool(state.done):
        break
    single = CL.episode_metrics("pp", dist, in_fr, actions)
    for k, v in single.items():
      np.testing.assert_allclose(batched[s_i][k], v, rtol=1e-5, atol=1e-4, err_msg=k)


def test_evaluate_app_on_a_tiny_checkpoint(tiny_sft_run, tmp_path):
  from endovla_jax import evaluate
  run_dir, _ = tiny_sft_run
  cfg = evaluate.EvaluateConfig(checkpoint=str(run_dir), task="pp", prompt="ib", episodes=2, max_steps=3,
                                render_size=64, videos=1)
  out = evaluate.run(cfg, tmp_path)
  metrics = json.loads((tmp_path / "metrics.json").read_text())
  assert set(metrics["closed_loop"]) == {"model", "oracle", "random"}
  for name in ("model", "oracle", "random"):
    m = metrics["closed_loop"][name]["pp"]
    assert m["episodes"] == 2 and 0.0 <= m["sr_r"] <= 1.0 and 0.0 <= m["sr_c"] <= 1.0
  assert "pp/ib/iou" in metrics["offline"]["metrics"]
  assert (tmp_path / "table.md").read_text().startswith("| Policy |")
  assert (tmp_path / "closed_loop_pp.png").exists()
  videos = sorted((tmp_path / "videos").glob("*.mp4"))
  assert len(videos) == 3 and all(v.stat().st_size > 0 for v in videos)
  assert out["closed_loop"]["model"]["pp"]["format_valid"] == 1.0  # the policy decodes under the grammar


def test_offline_metrics_on_hand_cases():
  from endovla_jax.eval.offline import Prediction, offline_metrics
  box = (100.0, 100.0, 50.0, 50.0)
  preds = [
      Prediction("pp", "ib", (1, 1), box, True, (1, 1), box),                         # right, IoU 1
      Prediction("pp", "ib", (1, 1), box, True, (-1, 1), (125.0, 100.0, 50.0, 50.0)),  # wrong, IoU 1/3
      Prediction("pp", "ib", (0, 0), box, False, (0, 0), None),                        # invalid: never correct
      Prediction("pp", "ia", (1, -1), box, True, (1, -1), None),
  ]
  out = offline_metrics(preds)
  m = out["metrics"]
  assert m["pp/ib/n"] == 3 and m["pp/ib/pr"] == pytest.approx(1 / 3)
  assert m["pp/ib/iou"] == pytest.approx((1 + 1 / 3 + 0) / 3)
  assert m["pp/ib/format_valid"] == pytest.approx(2 / 3)
  assert m["pp/ia/pr"] == 1.0 and "pp/ia/iou" not in m and m["all/ib/n"] == 3
  cm = np.asarray(out["confusion"]["pp/ib"])  # rows GT, columns predicted, in prompts.ACTIONS order
  assert cm[0, 0] == 1 and cm[0, 1] == 1 and cm[4, 4] == 1 and cm.sum() == 3
