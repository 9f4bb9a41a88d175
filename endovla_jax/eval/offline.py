"""Offline metrics on a labelled split (paper Tables 1 and 2): mean IoU (I_b), action precision rate PR
(I_a, I_b, I_d), the format-valid rate and the action confusion matrix, per task and prompt type.

Metric keys are flat, `"<task>/<prompt>/<metric>"` (plus `"all/<prompt>/<metric>"`), so sweep tables and
notebooks can index them without knowing the nesting.
"""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from typing import Iterable

import numpy as np

from endovla_jax.data.prompts import ACTION_INDEX, ACTIONS
from endovla_jax.rl.rewards import box_iou


@dataclasses.dataclass(frozen=True)
class Prediction:
  task: str
  prompt_type: str
  gt_action: tuple[int, int]
  gt_bbox: tuple[float, float, float, float] | None
  valid: bool                                 # the completion parsed in its prompt's format
  action: tuple[int, int]                     # parsed action ([0,0] when invalid)
  bbox: tuple[float, float, float, float] | None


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
      ious = [box_iou(r.bbox, r.gt_bbox) if r.valid and r.bbox is not None else 0.0 for r in rows]
      metrics[f"{key}/iou"] = float(np.mean(ious))
    cm = np.zeros((len(ACTIONS), len(ACTIONS)), dtype=np.int64)
    for r in rows:
      cm[ACTION_INDEX[tuple(r.gt_action)], ACTION_INDEX.get(tuple(r.action), ACTION_INDEX[(0, 0)])] += 1
    confusion[key] = cm.tolist()
  return {"metrics": metrics, "confusion": confusion, "actions": [list(a) for a in ACTIONS]}
