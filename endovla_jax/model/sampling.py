"""Batched sampling from Qwen2-VL: prefill + KV-cache decode loop in one jitted function.

`generate(model, batch, key, config)` runs, inside a single `jax.jit`:
  1. prefill: the vision tower and the whole left-padded prompt, writing the preallocated KV cache at 0..T-1;
  2. a `lax.while_loop` over new tokens that feeds one token per row, writes the cache at T + i, and stops early
     once every row has emitted an EOS token (or after `max_new_tokens`).

Positions follow transformers' `generate` for Qwen2-VL: prompt tokens take `get_rope_index`'s M-RoPE ids, and
the j-th new token of a row sits at position `n_valid + rope_delta + j` on all three axes (= the prompt's max
position + 1 + j), however much left padding the row has. The cache index is shared by all rows (T + j);
left padding only shows in the attention mask.

Log-probs. `logprobs_bn` are the *model's* log-probs of the chosen tokens: log-softmax of the raw logits at
temperature 1, with no top-k / top-p / grammar mask. This is what a GRPO/SFT forward pass over the same tokens
computes (the policy pi_theta of the ratio and of the KL), so old and new log-probs are comparable.
`sample_logprobs_bn` are the log-probs under the distribution actually sampled from (grammar mask, then
temperature, top-k, top-p; greedy counts as temperature 1 after the grammar mask): use them for importance
weights against the behaviour policy or to score a constrained output.

Compilation. One jitted function per (model graph, `SamplingConfig`, grammar functions), kept in a module-level
cache; inside it, jax.jit specialises on shapes, so there is one compile per (batch, prompt length bucket, number
of patches, max_new_tokens, sampling mode). Pad prompts to length buckets (the processor does) to bound it.
Model state travels as a pytree (`nnx.split` once by the caller or here, `nnx.merge` inside the jit).

`decode` is the model-independent loop (any `step_fn`), used by `generate` and testable on its own.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct

Array = jax.Array
# step_fn(cache, tokens_b, step) -> (logits_bv, cache): feed token `step - 1` of every row, get logits of `step`.
StepFn = Callable[[Any, Array, Array], tuple[Array, Any]]


@dataclasses.dataclass(frozen=True)
class SamplingConfig:
  """Static sampling settings (part of the compile key).

  temperature 0 means greedy (argmax). top_k 0 and top_p 1.0 switch those filters off. Filters apply in
  transformers' order: grammar mask, temperature, top-k, top-p.
  """
  max_new_tokens: int = 20
  temperature: float = 1.0
  top_k: int = 0
  top_p: float = 1.0

  def __post_init__(self):
    if self.max_new_tokens < 1:
      raise ValueError(f"SamplingConfig.max_new_tokens must be >= 1, got {self.max_new_tokens}")
    if self.temperature < 0:
      raise ValueError(f"SamplingConfig.temperature must be >= 0 (0 = greedy), got {self.temperature}")
    if self.top_k < 0:
      raise ValueError(f"SamplingConfig.top_k must be >= 0 (0 = off), got {self.top_k}")
    if not 0.0 < self.top_p <= 1.0:
      raise ValueError(f"SamplingConfig.top_p must be in (0, 1], got {self.top_p}")

  @property
  def greedy(self) -> bool:
    return self.temperature == 0.0


@struct.dataclass
class Constraint:
  """A token-level DFA that every row must follow (grammar-constrained decoding).

  `allowed_fn(table, state) -> bool[vocab]` and `advance_fn(table, state, token) -> state` act on one row's
  int32 state (vmapped here); `table` is a pytree of arrays (a jit argument, not a baked-in constant), `start`
  the initial state. The grammar must allow an EOS token once the answer is complete, or rows stop only at
  max_new_tokens. `endovla_jax.rl.grammar` builds these for the answer formats.
  """
  table: Any
  start: int = struct.field(pytree_node=False)
  allowed_fn: Callable[[Any, Array], Array] = struct.field(pytree_node=False)
  advance_fn: Callable[[Any, Array, Array], Array] = struct.field(pytree_node=False)


class SampleOutput(NamedTuple):
  """Result of `generate` / `decode` (n = max_new_tokens).

  tokens_bn: chosen token ids, `pad_id` after a row's EOS.
  logprobs_bn: model log-probs (raw logits, temperature 1) of the chosen tokens; 0 where mask is 0.
  sample_logprobs_bn: log-probs under the sampling distribution (see the module docstring); 0 where mask is 0.
  mask_bn: 1 for generated tokens up to and including the EOS token, 0 after.
  finished_b: the row emitted an EOS token (False: cut at max_new_tokens).
  """
  tokens_bn: Array
  logprobs_bn: Array
  sample_logprobs_bn: Array
  mask_bn: Array
  finished_b: Array


# --- logits processing ---------------------------------------------------------------------------------------

def process_logits(logits_bv: Array, config: SamplingConfig) -> Array:
  """Temperature, top-k, top-p (transformers' warpers) on fp32 logits; removed entries become -inf."""
  logits_bv = logits_bv.astype(jnp.float32)
  if config.greedy:
    return logits_bv
  logits_bv = logits_bv / config.temperature
  neg_inf = jnp.array(-jnp.inf, jnp.float32)
  if config.top_k > 0 and config.top_k < logits_bv.shape[-1]:
    kth_b1 = jax.lax.top_k(logits_bv, config.top_k)[0][:, -1:]
    logits_bv = jnp.where(logits_bv < kth_b1, neg_inf, logits_bv)
  if config.top_p < 1.0:
    # Keep the smallest prefix of the sorted distribution whose mass reaches top_p (at least one token): a token
    # is dropped when the mass strictly before it already covers top_p.
    sorted_bv = jnp.sort(logits_bv, axis=-1)[:, ::-1]
    probs_bv = jax.nn.softmax(sorted_bv, axis=-1)
    mass_before_bv = jnp.cumsum(probs_bv, axis=-1) - probs_bv
    keep_bv = mass_before_bv < config.top_p
    threshold_b1 = jnp.min(jnp.where(keep_bv, sorted_bv, jnp.inf), axis=-1, keepdims=True)
    logits_bv = jnp.where(logits_bv < threshold_b1, neg_inf, logits_bv)
  return logits_bv


def _token_logprob(logits_bv: Array, tokens_b: Array) -> Array:
  """log-softmax(logits)[token] per row, in fp32, without materialising the full log-softmax."""
  logits_bv = logits_bv.astype(jnp.float32)
  picked_b = jnp.take_along_axis(logits_bv, tokens_b[:, None], axis=-1)[:, 0]
  return picked_b - jax.nn.logsumexp(logits_bv, axis=-1)


# --- the model-independent decode loop -----------------------------------------------------------------------

def decode(step_fn: StepFn, logits0_bv: Array, cache: Any, key: Array, config: SamplingConfig, *,
           eos_ids: tuple[int, ...], pad_id: int, constraint: Constraint | None = None) -> SampleOutput:
  """Samples up to `config.max_new_tokens` tokens per row, given the logits after the prompt (traceable).

  `logits0_bv` are the logits at the last prompt position. Token i is drawn with `fold_in(key, i)`. The loop
  calls `step_fn` at most max_new_tokens - 1 times and exits once every row is finished.
  """
  b = logits0_bv.shape[0]
  n = config.max_new_tokens
  eos_e = jnp.asarray(eos_ids, jnp.int32)

  def choose(i, logits_bv, done_b, state_b):
    logits_bv = logits_bv.astype(jnp.float32)
    masked_bv = logits_bv
    if constraint is not None:
      allowed_bv = jax.vmap(constraint.allowed_fn, in_axes=(None, 0))(constraint.table, state_b)
      masked_bv = jnp.where(allowed_bv, logits_bv, -jnp.inf)
    processed_bv = process_logits(masked_bv, config)
    if config.greedy:
      tokens_b = jnp.argmax(processed_bv, axis=-1).astype(jnp.int32)
    else:
      tokens_b = jax.random.categorical(jax.random.fold_in(key, i), processed_bv, axis=-1).astype(jnp.int32)
    live_b = ~done_b
    tokens_b = jnp.where(live_b, tokens_b, pad_id)
    logp_b = jnp.where(live_b, _token_logprob(logits_bv, tokens_b), 0.0)
    slogp_b = jnp.where(live_b, _token_logprob(processed_bv, tokens_b), 0.0)
    if constraint is not None:
      next_b = jax.vmap(constraint.advance_fn, in_axes=(None, 0, 0))(constraint.table, state_b, tokens_b)
      state_b = jnp.where(live_b, next_b, state_b)
    done_b = done_b | jnp.isin(tokens_b, eos_e)
    return tokens_b, logp_b, slogp_b, live_b, done_b, state_b

  def record(bufs, i, tokens_b, logp_b, slogp_b, live_b):
    tok_bn, logp_bn, slogp_bn, mask_bn = bufs
    return (tok_bn.at[:, i].set(tokens_b), logp_bn.at[:, i].set(logp_b), slogp_bn.at[:, i].set(slogp_b),
            mask_bn.at[:, i].set(live_b.astype(jnp.int32)))

  bufs = (jnp.full((b, n), pad_id, jnp.int32), jnp.zeros((b, n), jnp.float32), jnp.zeros((b, n), jnp.float32),
          jnp.zeros((b, n), jnp.int32))
  state0_b = jnp.full((b,), constraint.start if constraint is not None else 0, jnp.int32)
  tokens_b, logp_b, slogp_b, live_b, done_b, state_b = choose(0, logits0_bv, jnp.zeros((b,), bool), state0_b)
  bufs = record(bufs, 0, tokens_b, logp_b, slogp_b, live_b)

  def cond(carry):
    i, _, done_b, *_ = carry
    return (i < n) & ~jnp.all(done_b)

  def body(carry):
    i, tokens_b, done_b, state_b, cache, bufs = carry
    logits_bv, cache = step_fn(cache, tokens_b, i)
    tokens_b, logp_b, slogp_b, live_b, done_b, state_b = choose(i, logits_bv, done_b, state_b)
    return i + 1, tokens_b, done_b, state_b, cache, record(bufs, i, tokens_b, logp_b, slogp_b, live_b)

  carry = (jnp.asarray(1, jnp.int32), tokens_b, done_b, state_b, cache, bufs)
  _, _, done_b, _, _, (tok_bn, logp_bn, slogp_bn, mask_bn) = jax.lax.while_loop(cond, body, carry)
  return SampleOutput(tok_bn, logp_bn, slogp_bn, mask_bn, done_b)
