"""Reading run directories and plotting their curves (used by notebooks/ and at the end of training)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from endovla_jax.train.run_dir import read_metrics

RL_CURVES = ("reward/total", "reward/iou", "reward/ma", "reward/format", "kl", "completion_length")
SFT_CURVES = ("loss", "lr", "grad_norm")
VISION_WARMUP_CURVES = ("loss", "iou", "lr")


def load_runs(paths: Iterable[str | os.PathLike]) -> dict[str, list[dict]]:
  """{run name: metrics rows}; the name is the directory's last two path parts (date/time_phase_task_prompt)."""
  runs = {}
  for p in paths:
    p = Path(p)
    runs[f"{p.parent.name}/{p.name}"] = read_metrics(p)
  return runs


def series(rows: Sequence[dict], key: str, phase: str | None = None) -> tuple[np.ndarray, np.ndarray]:
  """(steps, values) of one metric, skipping rows that do not have it."""
  pts = [(r["step"], r[key]) for r in rows
         if key in r and isinstance(r[key], (int, float)) and (phase is None or r["phase"] == phase)]
  if not pts:
    return np.zeros((0,)), np.zeros((0,))
  steps, values = zip(*pts)
  return np.asarray(steps), np.asarray(values, dtype=np.float64)


def smooth(values: np.ndarray, window: int) -> np.ndarray:
  """Trailing moving average (same length; the first points average what exists)."""
  if window <= 1 or len(values) == 0:
    return values
  c = np.cumsum(np.insert(values, 0, 0.0))
  idx = np.arange(1, len(values) + 1)
  lo = np.maximum(idx - window, 0)
  return (c[idx] - c[lo]) / (idx - lo)


def plot_curves(runs: dict[str, list[dict]], keys: Sequence[str], *, phase: str | None = None, window: int = 1,
                ncols: int = 3, figsize_per: tuple[float, float] = (4.0, 3.0)):
  """One panel per metric, one line per run (side by side comparison). Returns the matplotlib figure."""
  import matplotlib
  matplotlib.use("Agg", force=False)
  import matplotlib.pyplot as plt
  ncols = min(ncols, len(keys))
  nrows = -(-len(keys) // ncols)
  fig, axes = plt.subplots(nrows, ncols, figsize=(figsize_per[0] * ncols, figsize_per[1] * nrows), squeeze=False)
  for ax, key in zip(axes.flat, keys):
    for name, rows in runs.items():
      steps, values = series(rows, key, phase)
      if len(steps):
        ax.plot(steps, smooth(values, window), label=name)
    ax.set_title(key)
    ax.set_xlabel("step")
    ax.grid(alpha=0.3)
  for ax in list(axes.flat)[len(keys):]:
    ax.axis("off")
  handles, labels = axes.flat[0].get_legend_handles_labels()
  if handles:
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 3), fontsize="small")
  fig.tight_layout(rect=(0, 0.06 if handles else 0, 1, 1))
  return fig
