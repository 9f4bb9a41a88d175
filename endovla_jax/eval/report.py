"""What a closed-loop evaluation leaves for people to look at: the paper-layout table, plots and rollout videos."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from endovla_jax.data.prompts import ACTIONS
from endovla_jax.eval.closed_loop import Trajectory
from endovla_jax.sim.general import SEQUENCES

GREEN, RED, WHITE, YELLOW = (0, 200, 0), (0, 0, 230), (255, 255, 255), (0, 220, 255)  # BGR


def table_markdown(results: dict[str, dict[str, dict[str, float]]], prompt: str) -> str:
  """Paper Table 3 layout: rows = policies, columns = PP/AR SR(c), SR(r) and CC CR, SR (in %), for one prompt."""
  cols = [("pp", "sr_c", f"PP ({prompt}, c)"), ("pp", "sr_r", f"PP ({prompt}, r)"),
          ("ar", "sr_c", f"AR ({prompt}, c)"), ("ar", "sr_r", f"AR ({prompt}, r)"),
          ("cc", "cr", f"CC ({prompt}, CR)"), ("cc", "sr", f"CC ({prompt}, SR)")]
  lines = ["| Policy | " + " | ".join(c[2] for c in cols) + " | flip rate | format valid |",
           "|---|" + "---|" * (len(cols) + 2)]
  for policy, per_task in results.items():
    cells = []
    for task, key, _ in cols:
      v = per_task.get(task, {}).get(key)
      cells.append("-" if v is None else f"{100 * v:.1f}")
    flips = [m["flip_rate"] for m in per_task.values()]
    valid = [m["format_valid"] for m in per_task.values()]
    lines.append(f"| {policy} | " + " | ".join(cells) + f" | {np.mean(flips):.2f} | {100 * np.mean(valid):.1f} |")
  return "\n".join(lines) + "\n"


# Paper Table 4: (task, metric key, column header) in its order: CORL full + per target, fruit full + per target, hole.
TABLE4_COLUMNS: tuple[tuple[str, str, str], ...] = (
    (("corl", "sr_full", "CORL Full"),) + tuple(("corl", f"sr_{t}", f"{t}_FR") for t in SEQUENCES["corl"])
    + (("fruit", "sr_full", "Fruit Full"),) + tuple(("fruit", f"sr_{t}", f"{t}_FR") for t in SEQUENCES["fruit"])
    + (("hole", "sr_full", "Hole"),))


def table4_row(per_task: dict[str, dict[str, float]]) -> list[str]:
  """The Table 4 cells (SR in %, "-" where the task was not run) of one policy's {task: metrics}."""
  return ["-" if per_task.get(t, {}).get(k) is None else f"{100 * per_task[t][k]:.1f}" for t, k, _ in TABLE4_COLUMNS]


def table4_markdown(results: dict[str, dict[str, dict[str, float]]]) -> str:
  """Paper Table 4 layout: rows = policies, columns = CORL (full, per letter/icon within the FR), fruit (full,
  per fruit), hole; SR in %."""
  lines = ["| Model | " + " | ".join(c[2] for c in TABLE4_COLUMNS) + " |", "|---|" + "---|" * len(TABLE4_COLUMNS)]
  lines += [f"| {policy} | " + " | ".join(table4_row(per_task)) + " |" for policy, per_task in results.items()]
  return "\n".join(lines) + "\n"


def plot_distance_and_budget(trajs: dict[str, Trajectory], task: str, fr_radius_px: float, path: Path,
                             num_targets: int | None = None) -> None:
  """Left: mean distance of the target to the FR centre over steps (band = interquartile range); right: SR(r)
  (PP/AR: entered the FR) or CR (CC; sequential tasks: targets completed) as a function of the step budget,
  out of `num_targets` (default: the most any episode reached)."""
  import matplotlib
  matplotlib.use("Agg", force=False)
  import matplotlib.pyplot as plt
  fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(10, 3.6))
  for name, tr in trajs.items():
    d = tr.dist
    steps = np.arange(d.shape[0])
    ax0.plot(steps, d.mean(axis=1), label=name)
    ax0.fill_between(steps, np.percentile(d, 25, axis=1), np.percentile(d, 75, axis=1), alpha=0.2)
    if task == "cc" or task in SEQUENCES:
      k = num_targets or max(int(tr.cc_visited.max()), 1)
      budget = tr.cc_visited.mean(axis=1) / k
      ax1.set_ylabel("CR within budget")
    else:
      budget = np.maximum.accumulate(tr.in_fr, axis=0).mean(axis=1)
      ax1.set_ylabel("SR(r) within budget")
    ax1.plot(steps, budget, label=name)
  ax0.axhline(fr_radius_px, color="gray", ls="--", lw=1, label="FR radius")
  ax0.set_xlabel("step")
  ax0.set_ylabel("distance to FR centre (px)")
  ax1.set_xlabel("step budget")
  ax1.set_ylim(-0.02, 1.02)
  for ax in (ax0, ax1):
    ax.grid(alpha=0.3)
  ax0.legend(fontsize="small")
  fig.suptitle(task.upper())
  fig.tight_layout()
  fig.savefig(path, dpi=100)
  plt.close(fig)


def annotate(frame_rgb: np.ndarray, fr_radius_px: float, gt_box: Sequence[float] | None,
             pred_box: Sequence[float] | None, action_index: int | None) -> np.ndarray:
  """A BGR copy of the frame with the FR circle, GT box (green), predicted box (red) and the action arrow."""
  img = np.ascontiguousarray(frame_rgb[..., ::-1])
  h, w = img.shape[:2]
  c = (w // 2, h // 2)
  cv2.circle(img, c, int(round(fr_radius_px)), WHITE, 1, cv2.LINE_AA)
  for box, color in ((gt_box, GREEN), (pred_box, RED)):
    if box is not None and box[2] > 0 and box[3] > 0:
      x, y, bw, bh = (int(round(float(v))) for v in box)
      cv2.rectangle(img, (x, y), (x + bw, y + bh), color, 1)
  if action_index is not None:
    a1, a2 = ACTIONS[int(action_index)]
    if (a1, a2) != (0, 0):
      length = 0.18 * min(h, w)
      tip = (int(c[0] + a1 * length / np.sqrt(2)), int(c[1] - a2 * length / np.sqrt(2)))
      cv2.arrowedLine(img, c, tip, YELLOW, 2, cv2.LINE_AA, tipLength=0.3)
  return img


def write_videos(traj: Trajectory, fr_radius_px: float, out_dir: Path, prefix: str, fps: int = 5) -> list[Path]:
  """One mp4 per recorded env (the first V of the batch), each frame annotated with the action taken from it."""
  if traj.frames is None:
    return []
  out_dir.mkdir(parents=True, exist_ok=True)
  paths = []
  t1, v = traj.frames.shape[:2]
  h, w = traj.frames.shape[2:4]
  scale = max(1, 256 // max(h, w))
  for i in range(v):
    path = out_dir / f"{prefix}_{i}.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w * scale, h * scale))
    for t in range(t1):
      act = int(traj.actions[t, i]) if t < traj.actions.shape[0] else None
      pred = traj.pred_boxes[t, i] if traj.pred_boxes is not None and t < traj.pred_boxes.shape[0] else None
      img = annotate(traj.frames[t, i], fr_radius_px, traj.gt_boxes[t, i], pred, act)
      if scale > 1:
        img = cv2.resize(img, (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)
      writer.write(img)
      if traj.done[t, i]:
        break
    writer.release()
    paths.append(path)
  return paths
