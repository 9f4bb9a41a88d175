"""The JSONL dataset format: the generated small dataset passes the loader; bad rows fail naming file, line, field."""

import json
import os

import cv2
import numpy as np
import pytest

from endovla_jax.data import dataset as D
from endovla_jax.data import generate as G
from endovla_jax.data import labels as L
from endovla_jax.data import prompts as P


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
  out = str(tmp_path_factory.mktemp("sim_small"))
  cfg = G.GenerateConfig(out_dir=out, size="small", frame_size=64, batch=16, render_batch=8, seed=3)
  return out, G.generate(cfg)


def test_generated_rows_pass_the_loader(small_dataset):
  out, stats = small_dataset
  splits = {s: D.load_split(out, s) for s in D.SPLITS}
  assert all(not s.skipped for s in splits.values())
  assert sum(len(s) for s in splits.values()) == stats["total"] > 0
  for split, s in splits.items():
    for task in P.TASKS:
      counts = [0] * len(P.ACTIONS)
      for x in s.samples:
        if x.task == task:
          counts[P.ACTION_INDEX[x.action]] += 1
      assert counts == stats["counts"][split][task]
  # Episodes never straddle the split.
  eps = {s: {x.episode for x in split.samples} for s, split in splits.items()}
  assert not eps["train"] & eps["eval"]


def test_generated_labels_follow_the_paper_rules(small_dataset):
  """Re-derive every label from the written box with the labeler's numpy reference (PP/AR) and check the file."""
  out, _ = small_dataset
  for split in D.SPLITS:
    for s in D.load_split(out, split).samples:
      img = cv2.imread(s.image)
      assert img.shape == (s.height, s.width, 3)
      assert os.path.isfile(s.image_cross) and os.path.isfile(s.image_box)
      if s.task != "cc":
        assert L.action_for_box(s.bbox, (s.height, s.width)) == s.action
      else:
        assert s.action != (0, 0)  # CC has no [0, 0] class
      assert s.prompts["ib"][1] == P.answer_text("ib", s.action, s.bbox)


def test_stats_table(small_dataset):
  out, stats = small_dataset
  table = open(os.path.join(out, "stats.md")).read()
  assert "TS (PP)" in table and "ES (CC)" in table and "All Number" in table
  assert json.load(open(os.path.join(out, "stats.json")))["total"] == stats["total"]


def test_generation_is_deterministic(small_dataset, tmp_path):
  out, _ = small_dataset
  cfg = G.GenerateConfig(out_dir=str(tmp_path), size="small", frame_size=64, batch=16, render_batch=8, seed=3,
                         tasks=["pp"])
  G.generate(cfg)
  mine = [r for r in open(os.path.join(tmp_path, "train.jsonl"))]
  ref = [r for r in open(os.path.join(out, "train.jsonl")) if json.loads(r)["task"] == "pp"]
  assert mine == ref


# ----------------------------------------------------------------------------------------------- bad rows

def _write(tmp_path, rows, make_image=True):
  os.makedirs(tmp_path / "frames", exist_ok=True)
  if make_image:
    cv2.imwrite(str(tmp_path / "frames" / "a.png"), np.zeros((40, 40, 3), np.uint8))
  with open(tmp_path / "train.jsonl", "w") as f:
    for r in rows:
      f.write((r if isinstance(r, str) else json.dumps(r)) + "\n")
  return str(tmp_path / "train.jsonl")


def _good(**kw):
  row = D.make_row(image="frames/a.png", task="pp", bbox=[10, 12, 8, 6], action=[1, 1], width=40, height=40)
  row.update(kw)
  return row


def test_good_row_loads(tmp_path):
  _write(tmp_path, [_good(), _good(task="cc", action=[-1, -1], prompts={})])
  split = D.load_split(str(tmp_path), "train")
  assert len(split) == 2 and split.samples[1].prompts["ia"][1] == "[-1,-1]"  # missing prompts are filled in
  assert D.expand(split.samples, ("ia", "ib"))[1][1] == "ib"


@pytest.mark.parametrize("bad, field, words", [
    (dict(image="frames/missing.png"), "image", "not found"),
    (dict(bbox=[35, 10, 8, 6]), "bbox", "outside"),
    (dict(bbox=[-1, 10, 8, 6]), "bbox", "outside"),
    (dict(bbox=[10, 10, 0, 6]), "bbox", "> 0"),
    (dict(action=[1, 0]), "action", "unknown action"),
    (dict(action=[2, 1]), "action", "unknown action"),
    (dict(task="xx"), "task", "unknown task"),
    (dict(prompts={"ic": {"prompt": "p", "answer": "[1,1]"}}), "prompts.ic", "unknown prompt type"),
    (dict(prompts={"ia": {"prompt": "p", "answer": "[-1,1]"}}), "prompts.ia.answer", "does not match"),
    (dict(width="40"), "width", "positive integer"),
])
def test_bad_rows_name_file_line_and_field(tmp_path, bad, field, words):
  path = _write(tmp_path, [_good(), _good(), _good(**bad)])
  with pytest.raises(D.DatasetError, match=words) as err:
    D.load_split(str(tmp_path), "train")
  assert err.value.path == path and err.value.line == 3 and err.value.field == field
  assert f"{path}:3" in str(err.value) and repr(field) in str(err.value)


def test_missing_field_and_malformed_json(tmp_path):
  row = _good()
  del row["action"]
  path = _write(tmp_path, [_good(), row])
  with pytest.raises(D.DatasetError, match=f"{path}:2: field 'action': missing"):
    D.load_split(str(tmp_path), "train")
  _write(tmp_path, ['{"image": "frames/a.png", "task": "pp",'])
  with pytest.raises(D.DatasetError, match=r"train.jsonl:1: malformed JSON"):
    D.load_split(str(tmp_path), "train")


def test_skip_invalid_counts_and_reports(tmp_path):
  _write(tmp_path, [_good(), _good(action=[0, 1]), "not json", _good(bbox=[39, 39, 5, 5]), _good()])
  with pytest.warns(UserWarning, match="skipped 3 invalid row"):
    split = D.load_split(str(tmp_path), "train", skip_invalid=True)
  assert len(split) == 2 and len(split.skipped) == 3
  assert [m.split(":")[1] for m in split.skipped] == ["2", "3", "4"]


def test_missing_split_file(tmp_path):
  with pytest.raises(FileNotFoundError, match="eval.jsonl"):
    D.load_split(str(tmp_path), "eval")
