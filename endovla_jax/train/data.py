"""Training examples from a dataset split, and a deterministic, resumable batch iterator.

A training example is a (frame, prompt type) pair: the paper trains on I_a and I_b texts of every frame
(2 x N_t samples). Every example of a run is padded to one sequence length (the longest in the dataset, rounded
up to a multiple of 16) and every frame has the same size, so the jitted step compiles once.

Host cost. Decoding a PNG and resizing it costs milliseconds per frame, as much as a whole tiny training step on a
GPU: the `Batcher` keeps each frame's patches in memory once made (up to `cache_bytes`; the I_a and I_b examples
of a frame share them) and `prefetch` builds batches in several worker threads, in order.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import threading
from typing import Iterator, Sequence

import cv2
import numpy as np

from endovla_jax.data import prompts as P
from endovla_jax.data.augment import flip_frame
from endovla_jax.data.dataset import Sample
from endovla_jax.model.batch import model_batch
from endovla_jax.model.config import Qwen2VLConfig
from endovla_jax.model.processor import Example, Processor, image_grid_thw, preprocess_images

PROMPT_SETS = {"ia": ("ia",), "ib": ("ib",), "id": ("id",), "mix": ("ia", "ib")}
PROMPT_TYPE_INDEX = {p: i for i, p in enumerate(P.PROMPT_TYPES)}


@dataclasses.dataclass(frozen=True)
class TrainExample:
  sample: Sample
  prompt_type: str
  instruction: str
  answer: str
  image_path: str
  flip: str = ""  # the frame is mirrored before use ("h", "v", "hv"; endovla_jax.data.augment)


def prompt_types(prompt: str) -> tuple[str, ...]:
  if prompt not in PROMPT_SETS:
    raise ValueError(f"prompt={prompt!r}: expected one of {sorted(PROMPT_SETS)}")
  return PROMPT_SETS[prompt]


def make_examples(samples: Sequence[Sample], prompt: str, *, draw_box: bool = False,
                  target_names: dict[str, str] | None = None, paper_wording: bool = True,
                  flips: Sequence[str] | None = None) -> list[TrainExample]:
  """Frames x prompt types. `target_names` overrides the dataset's target names in the prompt texts; `flips`
  (one per sample) mirrors frames whose sample was already mirrored by `endovla_jax.data.augment.flip_sample`."""
  if flips is not None and len(flips) != len(samples):
    raise ValueError(f"make_examples: {len(flips)} flips for {len(samples)} samples")
  out = []
  for i, s in enumerate(samples):
    flip = "" if flips is None else flips[i]
    image = s.image_box if draw_box else s.image
    if draw_box and image is None:
      raise ValueError(f"data.draw_box=true but the row at line {s.line} ({s.image}) has no 'image_box' variant")
    target = (target_names or {}).get(s.task, s.target)
    for pt in prompt_types(prompt):
      instruction = P.prompt_text(pt, target, paper_wording=paper_wording)
      out.append(TrainExample(s, pt, instruction, P.answer_text(pt, s.action, s.bbox), image, flip))
  return out


def load_frame(path: str) -> np.ndarray:
  """RGB uint8 (H, W, 3) from a PNG/JPEG; a clear error if it cannot be read."""
  bgr = cv2.imread(path, cv2.IMREAD_COLOR)
  if bgr is None:
    raise FileNotFoundError(f"{path}: cannot read image")
  return bgr[..., ::-1].copy()


class PixelCache:
  """Preprocessed frames (patches) by (path, flip), kept up to a byte budget after first use; thread-safe. The
  batchers of one run (one processor) share one, so a frame is decoded once for the warm-up, SFT and RFT."""

  def __init__(self, max_bytes: int):
    self.max_bytes, self.bytes = max_bytes, 0
    self._arrays: dict[tuple[str, str], np.ndarray] = {}
    self._lock = threading.Lock()

  def get(self, key: tuple[str, str]) -> np.ndarray | None:
    return self._arrays.get(key)

  def put(self, key: tuple[str, str], pixel_values: np.ndarray) -> None:
    with self._lock:
      if self.bytes + pixel_values.nbytes <= self.max_bytes and key not in self._arrays:
        pixel_values.setflags(write=False)
        self._arrays[key] = pixel_values
        self.bytes += pixel_values.nbytes


class Batcher:
  """Turns examples into model batches for one processor / model config, at one fixed sequence length.

  With answers, batches also carry the answer positions: `target_pos_bk` (index t predicts token t + 1) and
  `target_mask_bk`, K = the longest answer rounded up to a multiple of 8, so the loss computes logits at K
  positions per row instead of T (the LM head over a 150k vocabulary is a large part of a real model's step).
  """

  def __init__(self, processor: Processor, cfg: Qwen2VLConfig, examples: Sequence[TrainExample], *,
               with_answer: bool = True, multiple: int = 16, cache_bytes: int = 2 << 30,
               pixel_cache: PixelCache | None = None):
    self.processor, self.cfg, self.examples = processor, cfg, list(examples)
    self.with_answer = with_answer
    self._tokens = [self._tokenize(e) for e in self.examples]
    longest = max((t.length for t in self._tokens), default=1)
    self.seq_len = -(-longest // multiple) * multiple
    answer = max((int(np.asarray(t.loss_mask).sum()) for t in self._tokens), default=1) if with_answer else 0
    self.answer_len = max(-(-answer // 8) * 8, 8)
    self.pixel_cache = pixel_cache if pixel_cache is not None else PixelCache(cache_bytes)

  def _tokenize(self, e: TrainExample):
    grid = image_grid_thw(e.sample.height, e.sample.width, self.processor.image_config)
    return self.processor.tokenize([grid], e.instruction, e.answer if self.with_answer else None)

  def pixels(self, index: int) -> np.ndarray:
    """The frame's patches (N, patch_dim), from the cache when there."""
    path, flip = self.examples[index].image_path, self.examples[index].flip
    cached = self.pixel_cache.get((path, flip))
    if cached is not None:
      return cached
    pixel_values, grid = preprocess_images([flip_frame(load_frame(path), flip)], self.processor.image_config)
    expected = np.asarray(self._tokens[index].image_grid_thw)
    if not np.array_equal(grid, expected):
      s = self.examples[index].sample
      raise ValueError(f"{path}: image grid {grid.tolist()} but the dataset row at line {s.line} declares "
                       f"{s.height}x{s.width} (grid {expected.tolist()})")
    self.pixel_cache.put((path, flip), pixel_values)
    return pixel_values

  def encode(self, index: int) -> Example:
    t = self._tokens[index]
    return Example(**{f.name: getattr(t, f.name) for f in dataclasses.fields(t)}, pixel_values=self.pixels(index))

  def batch(self, indices: Sequence[int], *, padding_side: str = "right") -> dict[str, np.ndarray]:
    """Model arrays plus per-row labels: gt_bbox_b4, gt_action_b2, prompt_type_b, example_index_b (and, with
    answers, target_pos_bk / target_mask_bk)."""
    encoded = [self.encode(int(i)) for i in indices]
    collated = self.processor.collate(encoded, padding_side=padding_side, buckets=[self.seq_len])
    out = model_batch(collated, self.cfg)
    if self.with_answer:
      out["target_pos_bk"], out["target_mask_bk"] = target_positions(out["loss_mask_bt"], self.answer_len)
    ex = [self.examples[int(i)] for i in indices]
    out["gt_bbox_b4"] = np.asarray([e.sample.bbox for e in ex], np.float32)
    out["gt_action_b2"] = np.asarray([e.sample.action for e in ex], np.int32)
    out["prompt_type_b"] = np.asarray([PROMPT_TYPE_INDEX[e.prompt_type] for e in ex], np.int32)
    out["example_index_b"] = np.asarray(indices, np.int32)
    return out


def target_positions(loss_mask_bt: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
  """The positions t whose next token (t + 1) is scored, left-aligned in (B, k), and their validity mask.

  Padding slots repeat position 0 with mask 0. A row with more than k scored tokens is an error (k comes from the
  dataset's longest answer)."""
  b = loss_mask_bt.shape[0]
  pos_bk, mask_bk = np.zeros((b, k), np.int32), np.zeros((b, k), np.int32)
  for r in range(b):
    idx = np.flatnonzero(loss_mask_bt[r, 1:])
    if len(idx) > k:
      raise ValueError(f"row {r}: {len(idx)} answer tokens, more than the {k} answer slots of this batcher")
    pos_bk[r, :len(idx)], mask_bk[r, :len(idx)] = idx, 1
  return pos_bk, mask_bk


@dataclasses.dataclass
class IteratorState:
  """Position of the iterator: the epoch and the number of examples of that epoch already consumed."""
  epoch: int = 0
  cursor: int = 0


class EpochIterator:
  """Batches of example indices in a seeded permutation per epoch; `state` after a batch says exactly where to
  resume, so a killed run neither repeats nor skips examples. The last partial batch of an epoch is dropped
  (counted in `dropped_per_epoch`) to keep one static batch shape."""

  def __init__(self, n: int, batch_size: int, seed: int, state: IteratorState | None = None):
    if n < batch_size:
      raise ValueError(f"{n} examples are fewer than one batch of {batch_size}")
    self.n, self.batch_size, self.seed = n, batch_size, seed
    self.state = state or IteratorState()
    self.dropped_per_epoch = n % batch_size

  def _order(self, epoch: int) -> np.ndarray:
    return np.random.default_rng([self.seed, epoch]).permutation(self.n)

  def __next__(self) -> np.ndarray:
    if self.state.cursor + self.batch_size > self.n:
      self.state = IteratorState(self.state.epoch + 1, 0)
    order = self._order(self.state.epoch)
    idx = order[self.state.cursor:self.state.cursor + self.batch_size]
    self.state = IteratorState(self.state.epoch, self.state.cursor + self.batch_size)
    return idx

  def __iter__(self) -> Iterator[np.ndarray]:
    return self


def prefetch(make_batch, index_batches: Iterator[np.ndarray], depth: int = 2, workers: int = 1):
  """Yields (indices, batch) in order, with `depth` batches prepared ahead by `workers` threads (PNG decode and
  resize release the GIL, so they overlap each other and the device step)."""
  depth = max(depth, workers)
  with concurrent.futures.ThreadPoolExecutor(max_workers=workers) as pool:
    pending = []
    for idx in index_batches:
      pending.append((idx, pool.submit(make_batch, idx)))
      if len(pending) > depth:
        i, fut = pending.pop(0)
        yield i, fut.result()
    for i, fut in pending:
      yield i, fut.result()
