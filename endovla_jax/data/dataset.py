"""The EndoVLA dataset format (JSONL + PNG) and its validating loader.

A dataset is a directory:

  <dataset_dir>/
    train.jsonl, eval.jsonl     one JSON object per line, one line per labelled frame
    frames/...                  PNG images, referenced by paths relative to <dataset_dir>
    stats.json, stats.md        optional (written by `endovla_jax.data.generate`)

One row = one frame with its label; the prompt/answer texts of every prompt type are in the row, and a training
sample is a (row, prompt type) pair (`expand`), so the paper's 2 x N_t samples for I_a + I_b come from N_t rows.
Fields (`*` = required; convert your own recordings by writing these):

  image*        str            PNG path relative to the dataset dir: the raw frame the policy sees
  task*         str            "pp" | "ar" | "cc"
  bbox*         [x, y, w, h]   target box in pixels of this frame, (x, y) = top-left corner, w, h > 0, inside frame
  action*       [a1, a2]       one of [1,1] [-1,1] [-1,-1] [1,-1] [0,0] (a1 +1 = right, a2 +1 = up)
  width*, height*  int         frame size in pixels
  target        str            target name used in the prompts (default per task: prompts.DEFAULT_TARGET_NAMES)
  prompts       {type: {"prompt": str, "answer": str}} for types in "ia" | "ib" | "id"; missing types are filled from
                endovla_jax.data.prompts; a given answer must equal `answer_text(type, action, bbox)`
  image_cross, image_box  str  optional variants (centre cross lines / GT box drawn), relative paths
  episode       str            optional; the generator splits train/eval by episode (no scene in both splits)
  step          int            optional; index of the frame in its episode

Example row:
  {"image": "frames/raw/pp_00003_007.png", "task": "pp", "target": "sphere polyp", "bbox": [212, 80, 41, 39],
   "action": [1, 1], "width": 400, "height": 400, "episode": "pp_00003", "step": 7,
   "prompts": {"ia": {"prompt": "I want you to act as ...", "answer": "[1,1]"}, ...}}

`load_split` validates every row and raises `DatasetError` naming the file, line and field; with
`skip_invalid=True` bad rows are skipped, counted and reported (warning + `Split.skipped`), never dropped silently.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import warnings
from typing import Any, Iterable, Sequence

from endovla_jax.data import prompts as P

SPLITS = ("train", "eval")


class DatasetError(ValueError):
  """A bad dataset row: `path:line: field: message`."""

  def __init__(self, path: str, line: int, field: str | None, message: str):
    self.path, self.line, self.field = path, line, field
    where = f"{path}:{line}" + (f": field {field!r}" if field else "")
    super().__init__(f"{where}: {message}")


@dataclasses.dataclass(frozen=True)
class Sample:
  """One validated row. `image` is an absolute path; `prompts` maps every prompt type to (prompt, answer)."""
  image: str
  task: str
  target: str
  bbox: tuple[float, float, float, float]
  action: tuple[int, int]
  width: int
  height: int
  prompts: dict[str, tuple[str, str]]
  episode: str | None = None
  step: int | None = None
  image_cross: str | None = None
  image_box: str | None = None
  line: int = 0


@dataclasses.dataclass(frozen=True)
class Split:
  """A loaded split: the valid samples and the messages of rows skipped with `skip_invalid=True`."""
  path: str
  samples: tuple[Sample, ...]
  skipped: tuple[str, ...] = ()

  def __len__(self) -> int:
    return len(self.samples)


def make_row(*, image: str, task: str, bbox: Sequence[float], action: Sequence[int], width: int, height: int,
             target: str | None = None, episode: str | None = None, step: int | None = None,
             image_cross: str | None = None, image_box: str | None = None,
             prompt_types: Sequence[str] = P.PROMPT_TYPES) -> dict[str, Any]:
  """A dataset row (dict ready for `json.dumps`) with the prompt/answer texts from `endovla_jax.data.prompts`."""
  target = target or P.DEFAULT_TARGET_NAMES[task]
  bbox = [round(float(v), 2) for v in bbox]
  action = [int(v) for v in action]
  row: dict[str, Any] = {"image": image, "task": task, "target": target, "bbox": bbox, "action": action,
                         "width": int(width), "height": int(height)}
  for key, value in (("episode", episode), ("step", step), ("image_cross", image_cross), ("image_box", image_box)):
    if value is not None:
      row[key] = value
  row["prompts"] = {pt: {"prompt": P.prompt_text(pt, target), "answer": P.answer_text(pt, action, bbox)}
                    for pt in prompt_types}
  return row


def write_jsonl(path: str, rows: Iterable[dict[str, Any]]) -> int:
  """Writes rows one JSON object per line; returns the number written."""
  n = 0
  with open(path, "w") as f:
    for row in rows:
      f.write(json.dumps(row, separators=(", ", ": ")) + "\n")
      n += 1
  return n


def _number(x: Any) -> bool:
  return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _integer(x: Any) -> bool:
  return isinstance(x, int) and not isinstance(x, bool)


def parse_row(row: Any, *, path: str, line: int, dataset_dir: str, check_files: bool = True) -> Sample:
  """Validates one decoded JSON row; raises `DatasetError` naming the field."""
  def fail(field: str | None, message: str):
    raise DatasetError(path, line, field, message)

  if not isinstance(row, dict):
    fail(None, f"expected a JSON object, got {type(row).__name__}")
  for field in ("image", "task", "bbox", "action", "width", "height"):
    if field not in row:
      fail(field, "missing required field")

  task = row["task"]
  if task not in P.TASKS:
    fail("task", f"unknown task {task!r}; expected one of {list(P.TASKS)}")
  width, height = row["width"], row["height"]
  for field, v in (("width", width), ("height", height)):
    if not _integer(v) or v <= 0:
      fail(field, f"expected a positive integer, got {v!r}")

  bbox = row["bbox"]
  if not (isinstance(bbox, list) and len(bbox) == 4 and all(_number(v) for v in bbox)):
    fail("bbox", f"expected [x, y, w, h] of 4 finite numbers, got {bbox!r}")
  x, y, w, h = (float(v) for v in bbox)
  if w <= 0 or h <= 0:
    fail("bbox", f"width and height must be > 0, got {bbox!r}")
  if x < 0 or y < 0 or x + w > width or y + h > height:
    fail("bbox", f"box {bbox!r} ([x, y, w, h], top-left) is outside the {width}x{height} frame")

  action = row["action"]
  if not (isinstance(action, list) and len(action) == 2 and all(_integer(v) for v in action)
          and tuple(action) in P.ACTION_INDEX):
    fail("action", f"unknown action {action!r}; expected one of {[list(a) for a in P.ACTIONS]}")
  action = (int(action[0]), int(action[1]))

  target = row.get("target", P.DEFAULT_TARGET_NAMES[task])
  if not isinstance(target, str) or not target:
    fail("target", f"expected a non-empty string, got {target!r}")

  images = {}
  for field in ("image", "image_cross", "image_box"):
    rel = row.get(field)
    if rel is None:
      continue
    if not isinstance(rel, str) or not rel or os.path.isabs(rel):
      fail(field, f"expected a path relative to the dataset dir, got {rel!r}")
    full = os.path.join(dataset_dir, rel)
    if check_files and not os.path.isfile(full):
      fail(field, f"image file not found: {full}")
    images[field] = full

  given = row.get("prompts", {})
  if not isinstance(given, dict):
    fail("prompts", f"expected an object {{prompt type: {{prompt, answer}}}}, got {type(given).__name__}")
  texts: dict[str, tuple[str, str]] = {}
  for pt in P.PROMPT_TYPES:
    texts[pt] = (P.prompt_text(pt, target), P.answer_text(pt, action, bbox))
  for pt, entry in given.items():
    field = f"prompts.{pt}"
    if pt not in P.PROMPT_TYPES:
      fail(field, f"unknown prompt type {pt!r}; expected one of {list(P.PROMPT_TYPES)}")
    if not (isinstance(entry, dict) and isinstance(entry.get("prompt"), str) and isinstance(entry.get("answer"), str)):
      fail(field, 'expected {"prompt": str, "answer": str}')
    if entry["answer"] != texts[pt][1]:
      fail(f"{field}.answer", f"{entry['answer']!r} does not match bbox/action (expected {texts[pt][1]!r})")
    texts[pt] = (entry["prompt"], entry["answer"])

  episode, step = row.get("episode"), row.get("step")
  if episode is not None and not isinstance(episode, str):
    fail("episode", f"expected a string, got {episode!r}")
  if step is not None and not _integer(step):
    fail("step", f"expected an integer, got {step!r}")
  return Sample(image=images["image"], task=task, target=target, bbox=(x, y, w, h), action=action, width=width,
                height=height, prompts=texts, episode=episode, step=step, image_cross=images.get("image_cross"),
                image_box=images.get("image_box"), line=line)


def load_split(dataset_dir: str, split: str, *, tasks: Sequence[str] | None = None, skip_invalid: bool = False,
               check_files: bool = True) -> Split:
  """Loads and validates `<dataset_dir>/<split>.jsonl`; `tasks` keeps only those tasks (after validation)."""
  path = os.path.join(dataset_dir, f"{split}.jsonl")
  if not os.path.isfile(path):
    raise FileNotFoundError(f"dataset split not found: {path} (expected one of {[s + '.jsonl' for s in SPLITS]})")
  if tasks is not None and any(t not in P.TASKS for t in tasks):
    raise ValueError(f"tasks {list(tasks)} must be a subset of {list(P.TASKS)}")
  samples, skipped = [], []
  with open(path) as f:
    for line_no, text in enumerate(f, start=1):
      if not text.strip():
        continue
      try:
        try:
          row = json.loads(text)
        except json.JSONDecodeError as e:
          raise DatasetError(path, line_no, None, f"malformed JSON: {e.msg} at column {e.colno}") from None
        sample = parse_row(row, path=path, line=line_no, dataset_dir=dataset_dir, check_files=check_files)
      except DatasetError as e:
        if not skip_invalid:
          raise
        skipped.append(str(e))
        continue
      if tasks is None or sample.task in tasks:
        samples.append(sample)
  if skipped:
    shown = "\n  ".join(skipped[:5])
    warnings.warn(f"{path}: skipped {len(skipped)} invalid row(s) of {len(skipped) + len(samples)}:\n  {shown}"
                  + ("\n  ..." if len(skipped) > 5 else ""), stacklevel=2)
  return Split(path=path, samples=tuple(samples), skipped=tuple(skipped))


def expand(samples: Sequence[Sample], prompt_types: Sequence[str] = ("ia", "ib")) -> list[tuple[Sample, str]]:
  """Training samples: every (row, prompt type) pair, row-major (the paper trains on I_a and I_b: 2 x N_t)."""
  for pt in prompt_types:
    if pt not in P.PROMPT_TYPES:
      raise ValueError(f"unknown prompt type {pt!r}; expected one of {P.PROMPT_TYPES}")
  return [(s, pt) for s in samples for pt in prompt_types]
