"""Simulator dataset generator: `python -m endovla_jax.data.generate [size=small] [seed=0] [frame_size=400]
[out_dir=...] [tasks=[pp,ar,cc]] ...` (Hydra, structured config `GenerateConfig`; no YAML needed).

Pipeline per task (all deterministic from `seed`):
  1. Rollouts, batched (vmap over `batch` envs, lax.scan over steps), without rendering: per episode a random
     scene and a trajectory that is either a teleoperation-like random walk (sticky random actions) or an
     oracle-guided approach (paper eq. 2 with a little action noise). Every step is a candidate frame, with a
     provisional label from the projected target centres.
  2. Episodes are split 80/20 into train/eval (a scene is never in both splits); candidates are deduplicated
     (a held pose repeats its frame) and drawn per action class to quotas scaled from the paper's Table 5
     (`scale`), at most `max_frames_per_episode` per episode.
  3. The drawn frames are rendered (batched) and labelled with the paper's rules from the renderer's exact masks
     (`endovla_jax.data.labels`); frames whose target is not visible (PP/AR) or whose CC label is undefined are
     rejected and counted. Each class is trimmed to its quota; shortfalls are reported in stats.
  4. Written: frames/{raw,cross,box}/<task>_<episode>_<step>.png (the paper's three variants: raw, centre cross
     lines, GT box drawn), train.jsonl / eval.jsonl (format: endovla_jax/data/dataset.py), stats.json, stats.md.
"""

from __future__ import annotations

import os

# MJX compiles pathologically slowly on CPU with XLA's fusion emitters (endovla_jax.xla_flags): set before jax
# starts. This entry point runs in its own process (the training app starts it as a subprocess), so the flag does
# not slow other computations.
from endovla_jax.xla_flags import set_mjx_cpu_flags  # noqa: E402

set_mjx_cpu_flags()

import dataclasses  # noqa: E402
import functools  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
from typing import Any  # noqa: E402

import cv2  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from endovla_jax.data import dataset as D  # noqa: E402
from endovla_jax.data import labels as L  # noqa: E402
from endovla_jax.data import prompts as P  # noqa: E402
from endovla_jax.sim import env as E  # noqa: E402
from endovla_jax.sim import policies as pol  # noqa: E402
from endovla_jax.sim import render as R  # noqa: E402
from endovla_jax.sim import robot as rb  # noqa: E402
from endovla_jax.sim import scene as S  # noqa: E402

log = logging.getLogger(__name__)

# Paper Table 5: frames per (split, task, action), actions in prompts.ACTIONS order [1,1] [-1,1] [-1,-1] [1,-1]
# [0,0].
PAPER_COUNTS = {
    "train": {"pp": (373, 69, 270, 216, 125), "ar": (67, 236, 493, 202, 132), "cc": (747, 458, 804, 824, 0)},
    "eval": {"pp": (113, 21, 61, 48, 36), "ar": (16, 62, 107, 40, 41), "cc": (191, 131, 201, 195, 0)},
}
SIZES = {"default": 1.0, "small": 0.01}


@dataclasses.dataclass
class GenerateConfig:
  out_dir: str = "data/sim"
  size: str = "default"                 # default (paper's Table 5, ~6.3k frames) | small (tests: ~50 frames)
  scale: float | None = None            # overrides the size preset: fraction of the paper's counts
  seed: int = 0
  frame_size: int = 400
  tasks: list[str] = dataclasses.field(default_factory=lambda: list(P.TASKS))
  lumen: str = "stomach"                # stomach | colon (SceneConfig.lumen)
  batch: int = 64                       # envs per rollout chunk
  render_batch: int = 16                # frames per render call
  render_shader: str = "xla"            # xla | pallas (RenderConfig.shader; pallas: one GPU kernel per pixel block)
  episode_steps: dict[str, int] = dataclasses.field(default_factory=lambda: {"pp": 30, "ar": 30, "cc": 60})
  oracle_fraction: float = 0.5          # episodes driven by the (noisy) oracle; the rest are random walks
  oracle_noise: float = 0.15            # probability of a random action in an oracle episode
  walk_keep: float = 0.7                # random walk: probability of repeating the previous action
  init_theta: float = 0.6               # start bending uniform in +-init_theta * motor limit
  max_frames_per_episode: int = 8
  episodes_factor: float = 2.5          # episodes rolled out per needed frame / max_frames_per_episode
  render_oversample: float = 1.25       # frames rendered per quota slot (provisional labels can change)
  eval_fraction: float = 0.2


def quotas(scale: float) -> dict[str, dict[str, list[int]]]:
  """Frames per split/task/action: the paper's counts times `scale` (at least 1 where the paper has any)."""
  return {split: {task: [max(1, round(c * scale)) if c else 0 for c in counts] for task, counts in by_task.items()}
          for split, by_task in PAPER_COUNTS.items()}


# --------------------------------------------------------------------------------------------------- rollouts

def make_rollout(env: E.EndoscopeEnv, steps: int, cfg: GenerateConfig):
  """jit(vmap) of one episode: (key, use_oracle) -> per-step records (T, ...) and the scene."""

  def episode(key, use_oracle):
    k_reset, k_pol = jax.random.split(key)
    state = env.reset(k_reset)

    def body(carry, t):
      state, prev = carry
      k_keep, k_rand, k_noise = jax.random.split(jax.random.fold_in(k_pol, t), 3)
      nexts = pol.lookahead(env, state)  # the 5 candidate next states: the oracle's look-ahead, reused to step
      oracle = pol.oracle_choice(env, state, nexts)
      rand = pol.random_action(k_rand)
      walk = jnp.where(jax.random.bernoulli(k_keep, cfg.walk_keep), prev, rand)
      noisy = jnp.where(jax.random.bernoulli(k_noise, cfg.oracle_noise), rand, oracle)
      action = jnp.where(use_oracle, noisy, walk)
      pos, rot = rb.camera_pose(state.data)
      info = state.info
      record = {"cam_pos": pos, "cam_rot": rot, "time": state.data.time, "theta": info["theta"],
                "label": info["label"], "ok": info["label_ok"]}
      chosen = jax.tree.map(lambda x: x[action], nexts)
      return (env.finish_step(state, *chosen), action), record

    _, records = jax.lax.scan(body, (state, jnp.int32(E.STOP)), jnp.arange(steps))
    return records, state.info["scene"]

  return jax.jit(jax.vmap(episode))


def rollouts(env: E.EndoscopeEnv, task: str, n_episodes: int, key: jax.Array, cfg: GenerateConfig):
  """All episodes of a task: host records (E, T, ...), scenes (E, ...) and whether each was oracle-driven."""
  fn = make_rollout(env, cfg.episode_steps[task], cfg)
  n_chunks = -(-n_episodes // cfg.batch)
  use_oracle = np.arange(n_chunks * cfg.batch) < round(cfg.oracle_fraction * n_chunks * cfg.batch)
  use_oracle = np.random.default_rng(cfg.seed).permutation(use_oracle)
  recs, scenes = [], []
  for c in tqdm(range(n_chunks), desc=f"{task}: rollouts ({cfg.batch} envs/chunk)", unit="chunk"):
    keys = jax.random.split(jax.random.fold_in(key, c), cfg.batch)
    r, s = fn(keys, jnp.asarray(use_oracle[c * cfg.batch:(c + 1) * cfg.batch]))
    recs.append(jax.tree.map(np.asarray, r))
    scenes.append(jax.tree.map(np.asarray, s))
  cat = lambda *xs: np.concatenate(xs)[:n_episodes]  # noqa: E731
  return jax.tree.map(cat, *recs), jax.tree.map(cat, *scenes), use_oracle[:n_episodes]


def draw_candidates(records, episodes: np.ndarray, quota: list[int], oversample: float, cap: int,
                    rng: np.random.Generator) -> list[tuple[int, int]]:
  """(episode, step) pairs drawn per provisional action class, <= cap per episode, one per motor command (a held
  command repeats its frame; with tissue motion on the frames differ slightly, but a repeat adds little)."""
  by_class: list[list[tuple[int, int]]] = [[] for _ in P.ACTIONS]
  for e in episodes:
    seen = set()
    for t in range(records["theta"].shape[1]):
      pose = tuple(np.round(records["theta"][e, t], 5))
      if not records["ok"][e, t] or pose in seen:
        continue
      seen.add(pose)
      by_class[P.ACTION_INDEX[tuple(int(v) for v in records["label"][e, t])]].append((int(e), t))
  chosen, per_episode = [], {}
  for a, cands in enumerate(by_class):
    want = math.ceil(quota[a] * oversample)
    for i in rng.permutation(len(cands)):
      if want == 0:
        break
      e, t = cands[i]
      if per_episode.get(e, 0) < cap:
        per_episode[e] = per_episode.get(e, 0) + 1
        chosen.append((e, t))
        want -= 1
  return sorted(chosen)


# ------------------------------------------------------------------------------------------------ rendering

@functools.lru_cache(maxsize=None)
def _renderer(rcfg: R.RenderConfig):
  """jit(vmap(render)) of frames at recorded poses and times, sensor noise keyed by (episode, step)."""
  def one(scene, time, pos, rot, key, e, t):
    noise_key = jax.random.fold_in(jax.random.fold_in(key, e), t)
    return R.render(S.scene_at_time(scene, time), pos, rot, rcfg, noise_key)

  return jax.jit(jax.vmap(one, in_axes=(0, 0, 0, 0, None, 0, 0)))


def render_frames(scenes, records, picks: list[tuple[int, int]], rcfg: R.RenderConfig, batch: int, key: jax.Array,
                  desc: str):
  """Renders the picked (episode, step) frames: rgb (N, H, W, 3) uint8, boxes (N, K, 4), visible (N, K)."""
  fn = _renderer(rcfg)
  out_rgb, out_boxes, out_vis = [], [], []
  for i in tqdm(range(0, len(picks), batch), desc=desc, unit="batch"):
    idx = picks[i:i + batch]
    pad = idx + [idx[-1]] * (batch - len(idx))  # a fixed batch shape compiles once
    e = np.array([p[0] for p in pad])
    t = np.array([p[1] for p in pad])
    out = fn(jax.tree.map(lambda x: x[e], scenes), records["time"][e, t], records["cam_pos"][e, t],
             records["cam_rot"][e, t], key, e, t)
    n = len(idx)
    out_rgb.append(np.asarray(out.rgb_hw3)[:n])
    out_boxes.append(np.asarray(out.boxes_k4)[:n])
    out_vis.append(np.asarray(out.visible_k)[:n])
  return np.concatenate(out_rgb), np.concatenate(out_boxes), np.concatenate(out_vis)


def final_label(task: str, boxes_k4: np.ndarray, visible_k: np.ndarray, frame_hw: tuple[int, int]):
  """The paper's label from the rendered masks' boxes: (box, action) or None if the frame is not labelable."""
  if task == "cc":
    target, box, action, valid = L.cc_label(boxes_k4, visible_k, frame_hw)
    return (box, action) if valid else None
  if not visible_k[0]:
    return None
  return boxes_k4[0], L.action_for_box(boxes_k4[0], frame_hw)


def variants(rgb: np.ndarray, box: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """BGR images: raw, with centre cross lines, with the GT box drawn."""
  bgr = np.ascontiguousarray(rgb[..., ::-1])
  h, w = bgr.shape[:2]
  thick = max(1, round(min(h, w) / 200))
  cross = bgr.copy()
  cv2.line(cross, (w // 2, 0), (w // 2, h - 1), (255, 255, 255), thick)
  cv2.line(cross, (0, h // 2), (w - 1, h // 2), (255, 255, 255), thick)
  boxed = bgr.copy()
  x, y, bw, bh = (int(round(v)) for v in box)
  cv2.rectangle(boxed, (x, y), (x + bw - 1, y + bh - 1), (0, 255, 0), thick)
  return bgr, cross, boxed


# ---------------------------------------------------------------------------------------------------- driver

def generate(cfg: GenerateConfig) -> dict[str, Any]:
  """Writes the dataset directory `cfg.out_dir`; returns the stats dict (also in stats.json)."""
  if cfg.size not in SIZES and cfg.scale is None:
    raise ValueError(f"size={cfg.size!r}: expected one of {sorted(SIZES)} (or set scale=)")
  for task in cfg.tasks:
    if task not in P.TASKS:
      raise ValueError(f"tasks: unknown task {task!r}; expected a subset of {list(P.TASKS)}")
  scale = cfg.scale if cfg.scale is not None else SIZES[cfg.size]
  want = quotas(scale)
  out = cfg.out_dir
  for variant in ("raw", "cross", "box"):
    os.makedirs(os.path.join(out, "frames", variant), exist_ok=True)
  rows = {split: [] for split in D.SPLITS}
  stats: dict[str, Any] = {"config": dataclasses.asdict(cfg), "scale": scale, "quota": want,
                           "counts": {s: {} for s in D.SPLITS}, "rejected": {}, "rendered": {}, "episodes": {}}
  key = jax.random.key(cfg.seed)
  rng = np.random.default_rng(cfg.seed)
  for ti, task in enumerate(cfg.tasks):
    env = E.make_env(task, render={"height": cfg.frame_size, "width": cfg.frame_size, "shader": cfg.render_shader},
                     render_frames=False, init_theta=cfg.init_theta, max_steps=cfg.episode_steps[task],
                     scene={"lumen": cfg.lumen})
    hw = env.cfg.frame_hw
    total = sum(sum(want[s][task]) for s in D.SPLITS)
    # Whole chunks: a partly used chunk would cost the same.
    n_episodes = math.ceil(cfg.episodes_factor * total / cfg.max_frames_per_episode / cfg.batch) * cfg.batch
    records, scenes, oracle = rollouts(env, task, n_episodes, jax.random.fold_in(key, ti), cfg)
    order = rng.permutation(n_episodes)
    n_eval = max(1, round(cfg.eval_fraction * n_episodes))
    split_eps = {"eval": np.sort(order[:n_eval]), "train": np.sort(order[n_eval:])}
    stats["episodes"][task] = {s: int(len(v)) for s, v in split_eps.items()}
    stats["episodes"][task]["oracle"] = int(oracle.sum())
    for split in D.SPLITS:
      quota = want[split][task]
      picks = draw_candidates(records, split_eps[split], quota, cfg.render_oversample,
                              cfg.max_frames_per_episode, rng)
      if not picks:
        raise RuntimeError(f"{task}/{split}: no labelable candidate frames in {len(split_eps[split])} episodes")
      rgb, boxes, visible = render_frames(scenes, records, picks, env.cfg.render, cfg.render_batch,
                                          jax.random.fold_in(key, 1000 + ti),
                                          desc=f"{task}/{split}: render {len(picks)} frames")
      counts = [0] * len(P.ACTIONS)
      rejected = 0
      for i, (e, t) in enumerate(picks):
        label = final_label(task, boxes[i], visible[i], hw)
        if label is None:
          rejected += 1
          continue
        box, action = label
        a = P.ACTION_INDEX[tuple(int(v) for v in action)]
        if counts[a] >= quota[a]:
          continue
        counts[a] += 1
        name = f"{task}_{e:05d}_{t:03d}.png"
        for variant, img in zip(("raw", "cross", "box"), variants(rgb[i], box)):
          cv2.imwrite(os.path.join(out, "frames", variant, name), img)
        rows[split].append(D.make_row(
            image=f"frames/raw/{name}", image_cross=f"frames/cross/{name}", image_box=f"frames/box/{name}",
            task=task, bbox=box, action=action, width=hw[1], height=hw[0], episode=f"{task}_{e:05d}", step=t))
      stats["counts"][split][task] = counts
      stats["rejected"][f"{task}/{split}"] = rejected
      stats["rendered"][f"{task}/{split}"] = len(picks)
  for split in D.SPLITS:
    D.write_jsonl(os.path.join(out, f"{split}.jsonl"), rows[split])
  stats["total"] = sum(len(r) for r in rows.values())
  stats["shortfall"] = {f"{s}/{t}/{list(P.ACTIONS[a])}": want[s][t][a] - stats["counts"][s][t][a]
                        for s in D.SPLITS for t in cfg.tasks for a in range(len(P.ACTIONS))
                        if stats["counts"][s][t][a] < want[s][t][a]}
  with open(os.path.join(out, "stats.json"), "w") as f:
    json.dump(stats, f, indent=1)
  with open(os.path.join(out, "stats.md"), "w") as f:
    f.write(stats_table(stats, cfg.tasks))
  log.info("wrote %d frames to %s\n%s", stats["total"], out, stats_table(stats, cfg.tasks))
  return stats


def stats_table(stats: dict[str, Any], tasks) -> str:
  """Markdown table in the layout of the paper's Table 5 (TS = train, ES = eval)."""
  head = "| MA | " + " | ".join(f"[{a1},{a2}]" for a1, a2 in P.ACTIONS) + " | All |\n"
  lines = [head, "|---" * (len(P.ACTIONS) + 2) + "|\n"]
  col = np.zeros(len(P.ACTIONS), int)
  for split, tag in (("train", "TS"), ("eval", "ES")):
    for task in tasks:
      c = stats["counts"][split].get(task, [0] * len(P.ACTIONS))
      col += np.asarray(c)
      cells = [("N/A" if task == "cc" and a == E.STOP and n == 0 else str(n)) for a, n in enumerate(c)]
      lines.append(f"| {tag} ({task.upper()}) | " + " | ".join(cells) + f" | {sum(c)} |\n")
  lines.append("| All Number | " + " | ".join(str(n) for n in col) + f" | {int(col.sum())} |\n")
  note = ""
  if stats.get("shortfall"):
    note = "\nShort of the quota (candidates ran out): " + ", ".join(f"{k}: -{v}" for k, v in
                                                                      stats["shortfall"].items()) + "\n"
  return "".join(lines) + note


def main() -> None:
  import hydra
  from hydra.core.config_store import ConfigStore
  from omegaconf import OmegaConf

  ConfigStore.instance().store(name="generate", node=GenerateConfig)
  # Keep Hydra from creating outputs/ directories: the dataset directory is the output.
  sys.argv += [a for a in ("hydra.output_subdir=null", "hydra.run.dir=.", "hydra/job_logging=stdout")
               if not any(x.startswith(a.split("=")[0]) for x in sys.argv[1:])]

  @hydra.main(version_base=None, config_name="generate")
  def _run(dcfg) -> None:
    generate(GenerateConfig(**OmegaConf.to_container(dcfg, resolve=True)))

  _run()


if __name__ == "__main__":
  main()
