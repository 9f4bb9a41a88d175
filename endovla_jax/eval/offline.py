"""Offline metrics on a labelled split (paper Tables 1 and 2): mean IoU (I_b), action precision rate PR
(I_a, I_b, I_d), the format-valid rate and the action confusion matrix, per task and prompt type.

Metric keys are flat, `"<task>/<prompt>/<metric>"` (plus `"all/<prompt>/<metric>"`), so sweep tables and
notebooks can index them without knowing the nesting.
"""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from typing import Iterable, Sequence

import numpy as np

from endovla_jax.data.prompts import ACTION_INDEX, ACTIONS


@dataclasses.dataclass(frozen=True)
class Prediction:
  task: str
  prompt_type: str
  gt_action: tuple[int, int]
  gt_bbox: tuple[float, float, float, float] | None
  valid: bool                                 # the completion parsed in its prompt's format
  action: tuple[int, int]                     # parsed action ([0,0] when invalid)
  bbox: tuple[float, float, float, float] | None


def box_iou(a: Sequence[float] | None, b: Sequence[float] | None) -> float:
  """IoU of two [x, y, w, h] boxes; 0 for a missing or degenerate box."""
  if a is None or b is None:
    return 0.0
  ax, ay, aw, ah = (float(v) for v in a)
  bx, by, bw, bh = (float(v) for v in b)
  if aw <= 0 or ah <= 0 or bw <= 0 or bh <= 0:
    return 0.0
  iw = max(0.0, min(ax + aw, bx + bw) - max(ax, bx))
  ih = max(0.0, min(ay + ah, by + bh) - max(ay, by))
  inter = iw * ih
  return inter / (aw * ah + bw * bh - inter)


def offline_metrics(preds: Iterable[Prediction]) -> dict[str, object]:
  """{"metrics": {key: value}, "confusion": {"<task>/<prompt>": 5x5 list (rows GT, cols predicted)}}."""
  groups: dict[tuple[str, str], list[Prediction]] = defaultdict(list)
  for p in preds:
    groups[(p.task, p.prompt_type)].append(p)
    groups[("all", p.prompt_type)].append(p)
  metrics: dict[str, float] = {}
  confusion: dict[str, list[list[int]]] = {}
  for (task, prompt), rows in sorted(groups.items()):
    key = f"{task}/{prompt}"
    correct = [tuple(r.action) == tuple(r.gt_action) and r.valid for r in rows]
    metrics[f"{key}/n"] = len(rows)
    metrics[f"{key}/pr"] = float(np.mean(correct))
    metrics[f"{key}/format_valid"] = float(np.mean([r.valid for r in rows]))
    if prompt == "ib":
      metrics[f"{key}/iou"] = float(np.mean([box_iou(r.bbox if r.valid else None, r.gt_bbox) for r in rows]))
    cm = np.zeros((len(ACTIONS), len(ACTIONS)), dtype=np.int64)
    for r in rows:
      cm[ACTION_INDEX[tuple(r.gt_action)], ACTION_INDEX.get(tuple(r.action), ACTION_INDEX[(0, 0)])] += 1
    confusion[key] = cm.tolist()
  return {"metrics": metrics, "confusion": confusion, "actions": [list(a) for a in ACTIONS]}
