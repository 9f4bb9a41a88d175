"""The policy that the simulator and the evaluation call: frames + prompt -> action, box, text, confidence.

`Policy.act(frames_bhw3_uint8, prompt_type, target_name)` preprocesses the frames on device
(`processor.preprocess_frames`), tiles the prompt's tokens (tokenized once per prompt and frame size), samples
with the jitted KV-cache sampler (greedy and grammar-constrained by default, so every output parses), and parses
each completion with `rewards.parse_text`.

Confidence of a row = the model's probability of its action text "[a1,a2]" given everything before it: the
product of the raw (temperature 1, unconstrained) probabilities of the tokens that produce the action's
characters, i.e. exp(sum of their `logprobs_bn`). A token that straddles the box's "]" and the action's "[" counts
as an action token. It is 0 for a row whose output does not parse (action [0, 0], `valid` False).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np

from endovla_jax.data.prompts import PROMPT_TYPES, prompt_text
from endovla_jax.model import processor as proc
from endovla_jax.model.hf_io import load_pretrained
from endovla_jax.model.qwen2vl import Qwen2VL, image_inputs
from endovla_jax.model.rope import get_rope_index
from endovla_jax.model.sampling import Constraint, Sampler, SampleOutput, SamplingConfig, grammar_constraint
from endovla_jax.rl import grammar
from endovla_jax.rl.rewards import HAS_BBOX, parse_text
from endovla_jax.sharding import ShardingPlan

# Long enough for the longest I_b answer the grammar admits, one token per character plus the stop token.
DEFAULT_SAMPLING = SamplingConfig(max_new_tokens=40, temperature=0.0)


@dataclasses.dataclass(frozen=True)
class ActResult:
  """What `Policy.act` returns for B frames."""
  action: np.ndarray         # (B, 2) int32 action vectors; [0, 0] where the output does not parse
  bbox: np.ndarray | None    # (B, 4) int32 [x, y, w, h] in frame pixels (zeros where invalid); None unless I_b
  text: list[str]            # decoded completions (special tokens removed)
  confidence: np.ndarray     # (B,) float32, see the module docstring
  valid: np.ndarray          # (B,) bool: the completion parses in the prompt type's format


class Policy:
  """Qwen2-VL + processor + sampling settings; `act` maps frames to actions."""

  def __init__(self, model: Qwen2VL, processor: proc.Processor, *, sampling: SamplingConfig = DEFAULT_SAMPLING,
               constrained: bool = True, pad_to_multiple: int = 64, seed: int = 0,
               plan: ShardingPlan | None = None, vision_call: str = "auto", mlp_copies: str = "auto"):
    """`pad_to_multiple`: prompts are left-padded to a multiple of this many tokens, so the three prompt
    types (and target names) share compiled samplers; 1 = no padding, so the prefill takes the sampler's
    causal-only form (one compile per prompt; +2-3% frames/s at batch 64 on an H100, nothing measurable at batch 1:
    benchmarks/RESULTS.md, session 43). `plan`: a device mesh over which the
    frames' rows are split (`endovla_jax.sharding`; the weights are placed by its rules). `vision_call`:
    `Sampler(vision_call=...)`; its default "auto" is "ahead" on one device: the vision tower dispatched as a call
    of its own, so the decoder's call is dispatched while it runs (same actions). `mlp_copies`:
    `Sampler(mlp_copies=...)`; "auto" keeps (N, K) copies of the decoder MLPs' weights for one frame's decode step
    on a GPU (+2.3 GB for the 2B); "none" saves that memory for a policy that always acts on many frames a call."""
    self.cfg = model.cfg
    self.model = model
    self.pad_to_multiple = pad_to_multiple
    self.processor = processor
    self.sampler = Sampler(model, sampling, plan=plan, vision_call=vision_call, mlp_copies=mlp_copies)
    self.grammar = (grammar.build_grammar(processor.tokenizer, vocab_size=self.cfg.text.vocab_size,
                                          stop_ids=self.cfg.eos_token_ids) if constrained else None)
    self._key = jax.random.key(seed)
    self._calls = 0
    self._preprocess = jax.jit(proc.preprocess_frames, static_argnums=1)
    self._batches: dict[tuple, dict[str, np.ndarray]] = {}
    self._constraints: dict[tuple, Constraint] = {}
    self._texts: dict[int, str] = {}

  @classmethod
  def from_pretrained(cls, path: str, *, dtype: str = "float32", param_dtype: str = "float32",
                      attention: str = "xla", decode_kernels: str = "auto", prefill_kernels: str = "xla",
                      batched_decode_attention: str = "auto", **kwargs) -> Policy:
    """From a local HF checkpoint directory (weights, config, tokenizer, preprocessor_config.json)."""
    model, _ = load_pretrained(path, dtype=dtype, param_dtype=param_dtype, attention=attention,
                               decode_kernels=decode_kernels, prefill_kernels=prefill_kernels,
                               batched_decode_attention=batched_decode_attention)
    return cls(model, proc.Processor.from_dir(path), **kwargs)

  def act(self, frames_bhw3_uint8: Any, prompt_type: str, target_name: str, *,
          key: jax.Array | None = None) -> ActResult:
    """Actions for a batch of uint8 RGB frames (B, H, W, 3) (numpy or a device array) under one prompt.

    `key` seeds sampling when the sampling config is stochastic (default: the policy's key folded with a call
    counter)."""
    if prompt_type not in PROMPT_TYPES:
      raise ValueError(f"Policy.act: unknown prompt type {prompt_type!r}; expected one of {PROMPT_TYPES}")
    shape = tuple(frames_bhw3_uint8.shape)
    if len(shape) != 4 or shape[-1] != 3 or shape[0] == 0:
      raise ValueError(f"Policy.act: frames must be (B, H, W, 3) with B >= 1, got shape {shape}")
    if frames_bhw3_uint8.dtype != np.uint8:
      raise TypeError(f"Policy.act: frames must be uint8, got {frames_bhw3_uint8.dtype}")
    b, h, w, _ = shape
    batch = dict(self._prompt_batch(prompt_type, target_name, b, h, w))
    batch["pixel_values_np"] = self._preprocess(frames_bhw3_uint8, self.processor.image_config)
    constraint = None if self.grammar is None else self._constraint(prompt_type, b)
    if key is None:
      key = jax.random.fold_in(self._key, self._calls)
      self._calls += 1
    out = self.sampler(batch, key, constraint=constraint)
    return self._parse(jax.device_get(out), prompt_type)

  def _prompt_batch(self, prompt_type: str, target_name: str, b: int, h: int, w: int) -> dict[str, np.ndarray]:
    """Host arrays of B copies of the prompt for H x W frames (cached: the simulator asks the same every step)."""
    cache_key = (prompt_type, target_name, b, h, w)
    if cache_key not in self._batches:
      cfg = self.cfg
      grid = proc.image_grid_thw(h, w, self.processor.image_config)
      ex = self.processor.tokenize([grid], prompt_text(prompt_type, target_name))
      pad = -ex.length % self.pad_to_multiple
      ids_bt = np.tile(np.pad(ex.input_ids, (pad, 0), constant_values=self.processor.special.pad)[None], (b, 1))
      mask_bt = np.tile((np.arange(pad + ex.length) >= pad).astype(np.int32)[None], (b, 1))
      grid_b3 = np.asarray([grid] * b, np.int32)
      pos_3bt, _ = get_rope_index(ids_bt, grid_b3, image_token_id=cfg.image_token_id,
                                  spatial_merge_size=cfg.vision.spatial_merge_size, attention_mask_bt=mask_bt)
      self._batches[cache_key] = dict(input_ids_bt=ids_bt, attention_mask_bt=mask_bt, position_ids_3bt=pos_3bt,
                                      image_grid_thw=grid_b3,
                                      **image_inputs(grid_b3, cfg.vision.spatial_merge_size))
    return self._batches[cache_key]

  def _constraint(self, prompt_type: str, b: int) -> Constraint:
    if (prompt_type, b) not in self._constraints:
      self._constraints[prompt_type, b] = grammar_constraint(self.grammar, [prompt_type] * b)
    return self._constraints[prompt_type, b]

  def _token_text(self, token: int) -> str:
    if token not in self._texts:
      self._texts[token] = self.processor.decode([token])
    return self._texts[token]

  def _parse(self, out: SampleOutput, prompt_type: str) -> ActResult:
    b = out.tokens_bn.shape[0]
    stop = set(self.cfg.eos_token_ids)
    actions = np.zeros((b, 2), np.int32)
    boxes = np.zeros((b, 4), np.int32)
    confidence = np.zeros((b,), np.float32)
    valid = np.zeros((b,), bool)
    texts = []
    for r in range(b):
      n = int(out.mask_bn[r].sum())
      ids = [int(t) for t in out.tokens_bn[r, :n]]
      if ids and ids[-1] in stop:
        ids = ids[:-1]
      text = self.processor.decode(ids)
      texts.append(text)
      parsed = parse_text(text, prompt_type)
      if not parsed.valid:
        continue
      valid[r] = True
      actions[r] = parsed.action
      if parsed.bbox is not None:
        boxes[r] = parsed.bbox
      confidence[r] = np.exp(self._action_logprob(ids, out.logprobs_bn[r, :len(ids)], text))
    return ActResult(action=actions, bbox=boxes if HAS_BBOX[prompt_type] else None, text=texts,
                     confidence=confidence, valid=valid)

  def _action_logprob(self, ids: list[int], logprobs_n: np.ndarray, text: str) -> float:
    """Sum of the log-probs of the tokens covering the trailing action text (from its last '[')."""
    pieces = [self._token_text(t) for t in ids]
    if "".join(pieces) != text:  # not concatenative here: locate token ends by decoding prefixes
      ends = [len(self.processor.decode(ids[:k + 1])) for k in range(len(ids))]
    else:
      ends = np.cumsum([len(p) for p in pieces]).tolist()
    start = text.rfind("[")
    return float(sum(lp for lp, end in zip(logprobs_n, ends) if end > start))
