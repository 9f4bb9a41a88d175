"""Contact sheet of random simulator frames with their GT boxes and labels (docs/sim_frames.png).

  python -m endovla_jax.sim.contact_sheet [--out docs/sim_frames.png] [--size 400] [--tile 256] [--per-task 16]

One 4-column grid per task (PP, AR, CC); the first half of each grid is the stomach lumen, the second the colon.
Poses come from `scene.sample_tip_pose` aimed near a target (a stand-in for the robot). Drawn: GT boxes (green),
for CC the labelled next-anticlockwise marker (yellow), the focus region (white circle) and the paper's action.
"""

from __future__ import annotations

import argparse
import functools
import os

import cv2
import jax
import numpy as np

from endovla_jax.data import labels
from endovla_jax.data.prompts import ACTION_NAMES
from endovla_jax.sim import render as R
from endovla_jax.sim import scene as S


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def _frames(keys, task: str, scfg: S.SceneConfig, rcfg: R.RenderConfig):
  scenes = jax.vmap(lambda k: S.sample_scene(k, task, scfg))(keys)
  pos, rot = jax.vmap(lambda k, s: S.sample_tip_pose(jax.random.fold_in(k, 1), s))(keys, scenes)
  return R.render_batch(scenes, pos, rot, rcfg)


def _annotate(rgb_hw3: np.ndarray, task: str, boxes_k4: np.ndarray, visible_k: np.ndarray, lumen: str):
  img = np.ascontiguousarray(rgb_hw3[..., ::-1])  # BGR for cv2
  h, w = img.shape[:2]
  s = max(1, round(h / 200))
  cv2.circle(img, (w // 2, h // 2), round(labels.fr_radius_px((h, w))), (255, 255, 255), 1, cv2.LINE_AA)
  for b, v in zip(boxes_k4, visible_k):
    if v:
      x, y, bw, bh = (int(t) for t in b)
      cv2.rectangle(img, (x, y), (x + bw - 1, y + bh - 1), (0, 255, 0), s)
  if task == "cc":
    idx, box, action, valid = labels.cc_label(boxes_k4, visible_k, (h, w))
    if valid:
      x, y, bw, bh = (int(t) for t in box)
      cv2.rectangle(img, (x - s, y - s), (x + bw - 1 + s, y + bh - 1 + s), (0, 255, 255), s)
    text = f"next={idx} {ACTION_NAMES[action]}" if valid else "<3 markers"
  else:
    text = ACTION_NAMES[labels.action_for_box(boxes_k4[0], (h, w))] if visible_k[0] else "not visible"
  cv2.putText(img, f"{task.upper()} {lumen}: {text}", (4, h - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.35 * s,
              (255, 255, 255), max(1, s // 2), cv2.LINE_AA)
  return img


def grid(tiles: list[np.ndarray], cols: int, tile: int | None = None) -> np.ndarray:
  """Equal-size images in a `cols`-wide grid (the last row padded black), each resized to `tile` px first."""
  if tile and tile != tiles[0].shape[0]:
    tiles = [cv2.resize(t, (tile, tile), interpolation=cv2.INTER_AREA) for t in tiles]
  tiles = tiles + [np.zeros_like(tiles[0])] * (-len(tiles) % cols)
  rows = [np.concatenate(tiles[r:r + cols], axis=1) for r in range(0, len(tiles), cols)]
  return np.concatenate(rows, axis=0)


def side_by_side(grids: list[np.ndarray]) -> np.ndarray:
  """Grids of equal height next to each other, separated by thin white gaps."""
  gap = np.full((grids[0].shape[0], max(4, grids[0].shape[1] // 100), 3), 255, np.uint8)
  return np.concatenate([x for g in grids for x in (g, gap)][:-1], axis=1)


def contact_sheet(size: int = 400, per_task: int = 16, seed: int = 0, cols: int = 4,
                  tile: int | None = None) -> np.ndarray:
  """BGR uint8 sheet: tasks side by side, each a `cols`-wide grid of `per_task` frames rendered at `size` and
  annotated, then resized to `tile` px (keeps the PNG small enough for the repository)."""
  rcfg = R.RenderConfig(height=size, width=size)
  grids = []
  for t_i, task in enumerate(S.TASKS):
    tiles = []
    for l_i, lumen in enumerate(S.LUMENS):
      n = per_task // 2 if l_i == 0 else per_task - per_task // 2
      keys = jax.random.split(jax.random.fold_in(jax.random.key(seed), 10 * t_i + l_i), n)
      out = jax.device_get(_frames(keys, task, S.SceneConfig(lumen=lumen), rcfg))
      tiles += [_annotate(out.rgb_hw3[i], task, out.boxes_k4[i], out.visible_k[i], lumen) for i in range(n)]
    grids.append(grid(tiles, cols, tile))
  return side_by_side(grids)


def sheet_cli(make_sheet, argv=None, *, description: str, out: str, per_task: int) -> None:
  """Command line of a contact-sheet writer: `make_sheet(size, per_task, seed, tile=...)` -> BGR image."""
  ap = argparse.ArgumentParser(description=description)
  ap.add_argument("--out", default=out)
  ap.add_argument("--size", type=int, default=400)
  ap.add_argument("--tile", type=int, default=256, help="saved tile size (frames are rendered at --size)")
  ap.add_argument("--per-task", type=int, default=per_task)
  ap.add_argument("--seed", type=int, default=0)
  args = ap.parse_args(argv)
  sheet = make_sheet(args.size, args.per_task, args.seed, tile=args.tile)
  os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
  if not cv2.imwrite(args.out, sheet):
    raise OSError(f"could not write {args.out}")
  print(f"wrote {args.out} ({sheet.shape[1]}x{sheet.shape[0]})")


def main(argv=None):
  sheet_cli(contact_sheet, argv, description=__doc__.splitlines()[0], out="docs/sim_frames.png", per_task=16)


if __name__ == "__main__":
  main()
