"""Training examples from a dataset split, and a deterministic, resumable batch iterator.

A training example is a (frame, prompt type) pair: the paper trains on I_a and I_b texts of every frame
(2 x N_t samples). Every example of a run is padded to one sequence length (the longest in the dataset, rounded
up to a multiple of 16) and every frame has the same size, so the jitted step compiles once.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
from typing import Iterator, Sequence

import cv2
import numpy as np

from endovla_jax.data import prompts as P
from endovla_jax.data.dataset import Sample
from endovla_jax.model.batch import model_batch
from endovla_jax.model.config import Qwen2VLConfig
from endovla_jax.model.processor import Processor, image_grid_thw

PROMPT_SETS = {"ia": ("ia",), "ib": ("ib",), "id": ("id",), "mix": ("ia", "ib")}
PROMPT_TYPE_INDEX = {p: i for i, p in enumerate(P.PROMPT_TYPES)}


@dataclasses.dataclass(frozen=True)
class TrainExample:
  sample: Sample
  prompt_type: str
  instruction: str
  answer: str
  image_path: str


def prompt_types(prompt: str) -> tuple[str, ...]:
  if prompt not in PROMPT_SETS:
    raise ValueError(f"prompt={prompt!r}: expected one of {sorted(PROMPT_SETS)}")
  return PROMPT_SETS[prompt]


def make_examples(samples: Sequence[Sample], prompt: str, *, draw_box: bool = False,
                  target_names: dict[str, str] | None = None, paper_wording: bool = True) -> list[TrainExample]:
  """Frames x prompt types. `target_names` overrides the dataset's target names in the prompt texts."""
  out = []
  for s in samples:
    image = s.image_box if draw_box else s.image
    if draw_box and image is None:
      raise ValueError(f"data.draw_box=true but the row at line {s.line} ({s.image}) has no 'image_box' variant")
    target = (target_names or {}).get(s.task, s.target)
    for pt in prompt_types(prompt):
      instruction = P.prompt_text(pt, target, paper_wording=paper_wording)
      out.append(TrainExample(s, pt, instruction, P.answer_text(pt, s.action, s.bbox), image))
  return out


def load_frame(path: str) -> np.ndarray:
  """RGB uint8 (H, W, 3) from a PNG/JPEG; a clear error if it cannot be read."""
  bgr = cv2.imread(path, cv2.IMREAD_COLOR)
  if bgr is None:
    raise FileNotFoundError(f"{path}: cannot read image")
  return bgr[..., ::-1].copy()


class Batcher:
  """Turns examples into model batches for one processor / model config, at one fixed sequence length."""

  def __init__(self, processor: Processor, cfg: Qwen2VLConfig, examples: Sequence[TrainExample], *,
               with_answer: bool = True, multiple: int = 16):
    self.processor, self.cfg, self.examples = processor, cfg, list(examples)
    self.with_answer = with_answer
    lengths = [self._tokenize(e).length for e in self.examples]
    longest = max(lengths) if lengths else 1
    self.seq_len = -(-longest // multiple) * multiple

  def _tokenize(self, e: TrainExample):
    grid = image_grid_thw(e.sample.height, e.sample.width, self.processor.image_config)
    return self.processor.tokenize([grid], e.instruction, e.answer if self.with_answer else None)

  def encode(self, index: int):
    e = self.examples[index]
    return self.processor.encode([load_frame(e.image_path)], e.instruction, e.answer if self.with_answer else None)

  def batch(self, indices: Sequence[int], *, padding_side: str = "right") -> dict[str, np.ndarray]:
    """Model arrays plus per-row labels: gt_bbox_b4, gt_action_b2, prompt_type_b, example_index_b."""
    encoded = [self.encode(int(i)) for i in indices]
    collated = self.processor.collate(encoded, padding_side=padding_side, buckets=[self.seq_len])
    out = model_batch(collated, self.cfg)
    ex = [self.examples[int(i)] for i in indices]
    out["gt_bbox_b4"] = np.asarray([e.sample.bbox for e in ex], np.float32)
    out["gt_action_b2"] = np.asarray([e.sample.action for e in ex], np.int32)
    out["prompt_type_b"] = np.asarray([PROMPT_TYPE_INDEX[e.prompt_type] for e in ex], np.int32)
    out["example_index_b"] = np.asarray(indices, np.int32)
    return out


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


def prefetch(make_batch, index_batches: Iterator[np.ndarray], depth: int = 2):
  """Yields (indices, batch) with `depth` batches prepared ahead in a worker thread (PNG decode + resize overlap
  the device step)."""
  with concurrent.futures.ThreadPoolExecutor(max_workers=1) as pool:
    pending = []
    for idx in index_batches:
      pending.append((idx, pool.submit(make_batch, idx)))
      if len(pending) > depth:
        i, fut = pending.pop(0)
        yield i, fut.result()
    for i, fut in pending:
      yield i, fut.result()
