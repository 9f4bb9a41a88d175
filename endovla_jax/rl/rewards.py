"""Verifiable rewards (paper eq. 5-7) computed on device from generated token arrays, plus the regex reference.

Parsing on device. The completion of a row is the concatenated text of its tokens where `mask_bt` is true, cut
at the first stop token (`<|im_end|>`/`<|endoftext|>`; the stop token itself is not text); special tokens are not
skipped (they make the completion invalid). Each token id maps to a fixed-width row of character codes
(`grammar.TokenLift.codes_vw`): tokens whose text can occur in the answer language (only a few dozen in Qwen2's
vocab, at most a handful of characters each) carry their codes padded with SKIP, every other token a single BAD
code. A `lax.scan` over the T*W codes of a row runs the answer DFA (`grammar.CHAR_DFA`) and accumulates the
integers of the box and the action in value registers chosen by the DFA state. Because the DFA is the same
language as `PATTERNS` and a BAD token can never be part of a matching string (it contains a character outside
the alphabet, or can't appear at any position of an answer), the parse is exact: it equals `reference_parse` on
`tokenizer.decode(kept ids)` whenever the tokenizer decodes concatenatively on the alphabet (grammar docstring).

Rewards. Unparsable (anything not in the language): format 0, IoU 0, MA 0, parsed action [0,0] (no motion) and
box [0,0,0,0]. Otherwise format 1, MA = 1 if the action equals the ground truth, IoU of the [x, y, w, h] boxes
(0 if either box has w <= 0 or h <= 0). Prompt types without a box (ia, id) get IoU 0: a constant within a GRPO
group, so it does not move advantages; log IoU over ib rows only.
"""

from __future__ import annotations

import dataclasses
import re
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from endovla_jax.data.prompts import PROMPT_TYPES
from endovla_jax.rl import grammar

Array = jax.Array

_INT = r"(0|[1-9][0-9]{0,%d})" % (grammar.MAX_INT_DIGITS - 1)
_A = r"(-1|0|1)"
_SEP = r", ?"
_ACTION = rf"\[{_A}{_SEP}{_A}\]"
# The answer language per prompt type, the same as `grammar.CHAR_DFA` (see grammar's docstring).
PATTERNS = {
    "ia": _ACTION,
    "ib": rf"\[{_INT}{_SEP}{_INT}{_SEP}{_INT}{_SEP}{_INT}\]{_ACTION}",
    "id": "(?:" + "|".join(re.escape(w) for w in grammar.DIRECTIONS) + ")" + _ACTION,
}
_REGEX = {k: re.compile(v) for k, v in PATTERNS.items()}
HAS_BBOX = {"ia": False, "ib": True, "id": False}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RewardWeights:
  """Weights of the reward terms (a pytree of floats: pass it to jitted functions or close over it)."""
  iou: float = 1.0
  ma: float = 1.0
  format: float = 1.0


class ParsedText(NamedTuple):
  """A host-side parse of one completion text."""
  valid: bool
  bbox: tuple[int, int, int, int] | None   # None when invalid or the prompt type has no box
  action: tuple[int, int]                   # (0, 0) when invalid


def _prompt_type_name(prompt_type: str | int) -> str:
  if isinstance(prompt_type, (int, np.integer)) and 0 <= prompt_type < len(PROMPT_TYPES):
    return PROMPT_TYPES[prompt_type]
  if prompt_type in PROMPT_TYPES:
    return prompt_type
  raise ValueError(f"unknown prompt type {prompt_type!r}; expected one of {PROMPT_TYPES} or its index")


def _parsed(match: re.Match | None, prompt_type: str) -> ParsedText:
  if match is None:
    return ParsedText(False, None, (0, 0))
  ints = tuple(int(g) for g in match.groups())
  bbox = ints[:4] if HAS_BBOX[prompt_type] else None
  return ParsedText(True, bbox, ints[-2:])


def reference_parse(text: str, prompt_type: str | int) -> ParsedText:
  """Plain-Python parse: the whole `text` must be an answer of `prompt_type` (name or PROMPT_TYPES index)."""
  prompt_type = _prompt_type_name(prompt_type)
  return _parsed(_REGEX[prompt_type].fullmatch(text), prompt_type)


def parse_text(text: str, prompt_type: str | int, *, strict: bool = True) -> ParsedText:
  """Host parse for evaluation. strict: as the rewards (whole text). strict=False: first answer found anywhere
  in the text (for models not trained on the format, e.g. the paper's untrained-base-model table)."""
  if strict:
    return reference_parse(text, prompt_type)
  prompt_type = _prompt_type_name(prompt_type)
  return _parsed(_REGEX[prompt_type].search(text), prompt_type)


def box_iou(a: Sequence[float], b: Sequence[float]) -> float:
  """Host IoU of two [x, y, w, h] boxes; 0 if either is degenerate (the plain-Python reference of iou_xywh)."""
  ax, ay, aw, ah = (float(v) for v in a)
  bx, by, bw, bh = (float(v) for v in b)
  if min(aw, ah, bw, bh) <= 0:
    return 0.0
  iw = max(0.0, min(ax + aw, bx + bw) - max(ax, bx))
  ih = max(0.0, min(ay + ah, by + bh) - max(ay, by))
  inter = iw * ih
  return inter / (aw * ah + bw * bh - inter)


def reference_rewards(text: str, gt_bbox: Sequence[float], gt_action: Sequence[int], prompt_type: str | int,
                      weights: RewardWeights = RewardWeights()) -> tuple[float, dict[str, float]]:
  """Plain-Python rewards of one completion text: (total, {"iou", "ma", "format"})."""
  p = reference_parse(text, prompt_type)
  terms = {
      "iou": box_iou(p.bbox, gt_bbox) if p.bbox is not None else 0.0,
      "ma": float(p.valid and p.action == tuple(int(v) for v in gt_action)),
      "format": float(p.valid),
  }
  total = weights.iou * terms["iou"] + weights.ma * terms["ma"] + weights.format * terms["format"]
  return total, terms


class ParserTables(NamedTuple):
  """Device tables of the token parser (a pytree)."""
  codes_vw: Array    # (V, W) int8 per-token character codes (grammar.TokenLift)
  is_stop_v: Array   # (V,) bool
  trans_sc: Array    # (S, N_CODES) int32 character DFA
  field_s: Array     # (S,) int32 value register per state, -1 none
  accept_s: Array    # (S,) bool
  start_p: Array     # (P,) int32 start state per prompt type
  has_bbox_p: Array  # (P,) bool


def build_parser_tables(tokenizer, *, vocab_size: int | None = None,
                        stop_ids: Sequence[int] | None = None) -> ParserTables:
  """Device tables for `parse_tokens` / `compute_rewards` (arguments as `grammar.token_lift`, cached there)."""
  lift = grammar.token_lift(tokenizer, vocab_size=vocab_size, stop_ids=stop_ids)
  dfa = grammar.CHAR_DFA
  return ParserTables(jnp.asarray(lift.codes_vw), jnp.asarray(lift.is_stop_v), jnp.asarray(dfa.trans_sc),
                      jnp.asarray(dfa.field_s), jnp.asarray(dfa.accept_s), jnp.asarray(dfa.start_p),
                      jnp.asarray([HAS_BBOX[p] for p in PROMPT_TYPES]))


class Parsed(NamedTuple):
  valid_b: Array    # (B,) bool: the completion is in the answer language of its prompt type
  bbox_b4: Array    # (B, 4) int32 [x, y, w, h]; zeros if invalid or no box in the format
  action_b2: Array  # (B, 2) int32; [0, 0] if invalid


def _parse_one(tokens_t: Array, mask_t: Array, prompt_type: Array, tables: ParserTables):
  stop_t = tables.is_stop_v[tokens_t] & mask_t
  keep_t = mask_t & (jnp.cumsum(stop_t) == 0)
  codes = jnp.where(keep_t[:, None], tables.codes_vw[tokens_t], grammar.SKIP).reshape(-1).astype(jnp.int32)
  fields = jnp.arange(grammar.N_FIELDS)

  def step(carry, code):
    state, vals, neg = carry
    state = tables.trans_sc[state, code]
    into = fields == tables.field_s[state]
    vals = jnp.where(into & (code < 10), vals * 10 + code, vals)  # digits have codes 0..9
    neg = neg | (into & (code == grammar.CODE["-"]))
    return (state, vals, neg), None

  init = (tables.start_p[prompt_type], jnp.zeros(grammar.N_FIELDS, jnp.int32), jnp.zeros(grammar.N_FIELDS, bool))
  (state, vals, neg), _ = jax.lax.scan(step, init, codes)
  valid = tables.accept_s[state]
  vals = jnp.where(neg, -vals, vals)
  bbox = jnp.where(valid & tables.has_bbox_p[prompt_type], vals[:4], 0)
  action = jnp.where(valid, vals[4:], 0)
  return valid, bbox, action


def parse_tokens(tokens_bt: Array, mask_bt: Array, prompt_type_b: Array, tables: ParserTables) -> Parsed:
  """Parse generated tokens (B, T) where `mask_bt` marks completion tokens (ids elsewhere are ignored).

  prompt_type_b: (B,) int index into PROMPT_TYPES (a batch may mix prompt types).
  """
  if tokens_bt.ndim != 2 or mask_bt.shape != tokens_bt.shape:
    raise ValueError(f"parse_tokens: tokens {tokens_bt.shape} and mask {mask_bt.shape} must both be (B, T)")
  prompt_type_b = jnp.broadcast_to(jnp.asarray(prompt_type_b, jnp.int32), tokens_bt.shape[:1])
  return Parsed(*jax.vmap(_parse_one, in_axes=(0, 0, 0, None))(tokens_bt, mask_bt.astype(bool), prompt_type_b,
                                                                   tables))


def iou_xywh(a_n4: Array, b_n4: Array) -> Array:
  """IoU of [x, y, w, h] boxes (..., 4) -> (...,) float32; 0 if either box has w <= 0 or h <= 0."""
  a = jnp.asarray(a_n4, jnp.float32)
  b = jnp.asarray(b_n4, jnp.float32)
  iw = jnp.maximum(0.0, jnp.minimum(a[..., 0] + a[..., 2], b[..., 0] + b[..., 2]) - jnp.maximum(a[..., 0], b[..., 0]))
  ih = jnp.maximum(0.0, jnp.minimum(a[..., 1] + a[..., 3], b[..., 1] + b[..., 3]) - jnp.maximum(a[..., 1], b[..., 1]))
  inter = iw * ih
  union = a[..., 2] * a[..., 3] + b[..., 2] * b[..., 3] - inter
  ok = (jnp.minimum(a[..., 2], a[..., 3]) > 0) & (jnp.minimum(b[..., 2], b[..., 3]) > 0)
  return jnp.where(ok, inter / jnp.where(ok, union, 1.0), 0.0)


def compute_rewards(tokens_bt: Array, mask_bt: Array, gt_bbox_b4: Array, gt_action_b2: Array, prompt_type_b: Array,
                    tables: ParserTables, weights: RewardWeights = RewardWeights()
                    ) -> tuple[Array, dict[str, Array]]:
  """Total reward (B,) float32 and the raw terms {"iou", "ma", "format"} (each (B,) float32) for logging."""
  batch = tokens_bt.shape[0]
  if jnp.shape(gt_bbox_b4) != (batch, 4) or jnp.shape(gt_action_b2) != (batch, 2):
    raise ValueError(f"compute_rewards: gt_bbox {jnp.shape(gt_bbox_b4)} / gt_action {jnp.shape(gt_action_b2)} must "
                     f"be ({batch}, 4) / ({batch}, 2) for tokens {tokens_bt.shape}")
  p = parse_tokens(tokens_bt, mask_bt, prompt_type_b, tables)
  has_bbox = tables.has_bbox_p[jnp.broadcast_to(jnp.asarray(prompt_type_b, jnp.int32), p.valid_b.shape)]
  terms = {
      "iou": jnp.where(p.valid_b & has_bbox, iou_xywh(p.bbox_b4, gt_bbox_b4), 0.0),
      "ma": (p.valid_b & jnp.all(p.action_b2 == jnp.asarray(gt_action_b2, jnp.int32), axis=-1)).astype(jnp.float32),
      "format": p.valid_b.astype(jnp.float32),
  }
  total = weights.iou * terms["iou"] + weights.ma * terms["ma"] + weights.format * terms["format"]
  return total, terms
