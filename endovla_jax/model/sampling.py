"""Batched sampling from Qwen2-VL: prefill + KV-cache decode loop in one jitted function.

`Sampler(model, config)(batch, key)` (or the one-off `generate(model, batch, key, config)`) runs, inside a
single `jax.jit`:
  1. prefill: the vision tower and the whole left-padded prompt, writing the preallocated KV cache at 0..T-1;
  2. a `lax.while_loop` over new tokens that feeds one token per row, writes the cache at T + i, and stops early
     once every row has emitted an EOS token (or after `max_new_tokens`), testing that every
     `exit_check_interval` steps; with `exit_check_interval=0` a loop of static trip count that always runs
     max_new_tokens - 1 steps (no loop test at all: XLA may then capture the whole loop as one CUDA graph).

Positions follow transformers' `generate` for Qwen2-VL: prompt tokens take `get_rope_index`'s M-RoPE ids, and
the j-th new token of a row sits at position `n_valid + rope_delta + j` on all three axes (= the prompt's max
position + 1 + j), however much left padding the row has. The cache index is shared by all rows (T + j);
left padding only shows in the attention mask.

Log-probs. `logprobs_bn` are the *model's* log-probs of the chosen tokens: log-softmax of the raw logits at
temperature 1, with no top-k / top-p / grammar mask. This is what a GRPO/SFT forward pass over the same tokens
computes (the policy pi_theta of the ratio and of the KL), so old and new log-probs are comparable.
`sample_logprobs_bn` are the log-probs under the distribution actually sampled from (grammar mask, EOS ban,
temperature, top-k, top-p; greedy counts as temperature 1 after the masks): use them for importance weights
against the behaviour policy or to score a constrained output. Under a grammar over its alphabet
(`grammar_constraint`'s default) the loop computes the logits of the alphabet's tokens only and `logprobs_bn`
come from one LM-head pass over the kept hidden states after the loop (`model_logprobs`): the same values.

Compilation. One jitted function per (model graph, state structure, `SamplingConfig`), kept in a module-level
cache; jax.jit specialises it on shapes and on the constraint's functions, so there is one compile per (batch,
prompt length bucket, number of patches, sampling config, constrained or not, padded or not: a batch whose host
mask has no padding takes the causal-only prefill, `is_unpadded`). Pad prompts to length buckets
(`processor.collate(buckets=...)`) to bound it. The model is split once (`nnx.split`) and merged inside the jit.

`decode` is the model-independent loop (any `step_fn`), used by `Sampler` and testable on its own.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct

from endovla_jax import sharding
from endovla_jax.data.prompts import PROMPT_TYPES
from endovla_jax.model import decode_kernels, vision_mosaic
from endovla_jax.model.rope import text_position_ids
from endovla_jax.model.text import init_cache
from endovla_jax.rl import grammar

Array = jax.Array
# step_fn(cache, tokens_b, step) -> (logits_bv, cache): feed token `step - 1` of every row, get logits of `step`.
StepFn = Callable[[Any, Array, Array], tuple[Array, Any]]


@dataclasses.dataclass(frozen=True)
class SamplingConfig:
  """Static sampling settings (part of the compile key).

  temperature 0 means greedy (argmax). top_k 0 and top_p 1.0 switch those filters off. Filters apply in
  transformers' order: grammar mask, EOS ban before `min_new_tokens`, temperature, top-k, top-p.

  `cache_layout`: the KV cache as one array per layer ("per_layer": a layer's attention reads its own array) or
  one (L, B, S, n_kv, head_dim) array for keys and one for values ("stacked"; XLA copies a layer's slice of the
  stack out for the attention's GEMM: two whole-layer copies a layer and decode step, ~5 ms of a 2B batch-64 call
  on an H200). Calls whose decode runs the fused batch-1 Pallas step always take "stacked" (its kernels update
  the stack in place). Same values either way.
  """
  max_new_tokens: int = 20
  min_new_tokens: int = 0
  exit_check_interval: int = 1  # decode steps between tests for "all rows finished"; 0 = never (see `decode`)
  temperature: float = 1.0
  top_k: int = 0
  top_p: float = 1.0
  cache_layout: str = "per_layer"

  def __post_init__(self):
    if self.max_new_tokens < 1:
      raise ValueError(f"SamplingConfig.max_new_tokens must be >= 1, got {self.max_new_tokens}")
    if self.exit_check_interval < 0:
      raise ValueError(f"SamplingConfig.exit_check_interval must be >= 0 (0 = never exit early), "
                       f"got {self.exit_check_interval}")
    if not 0 <= self.min_new_tokens <= self.max_new_tokens:
      raise ValueError(f"SamplingConfig.min_new_tokens must be in [0, max_new_tokens], got {self.min_new_tokens}")
    if self.temperature < 0:
      raise ValueError(f"SamplingConfig.temperature must be >= 0 (0 = greedy), got {self.temperature}")
    if self.top_k < 0:
      raise ValueError(f"SamplingConfig.top_k must be >= 0 (0 = off), got {self.top_k}")
    if not 0.0 < self.top_p <= 1.0:
      raise ValueError(f"SamplingConfig.top_p must be in (0, 1], got {self.top_p}")
    if self.cache_layout not in CACHE_LAYOUTS:
      raise ValueError(f"SamplingConfig.cache_layout must be one of {CACHE_LAYOUTS}, got {self.cache_layout!r}")

  @property
  def greedy(self) -> bool:
    return self.temperature == 0.0


@struct.dataclass
class Constraint:
  """A token-level DFA that every row must follow (grammar-constrained decoding).

  `allowed_fn(table, state) -> bool[vocab]` and `advance_fn(table, state, token) -> state` act on one row's
  int32 state (vmapped here); `table` is a pytree of arrays (a jit argument, not a baked-in constant) and
  `start_b` the initial state of each row (rows may follow different formats). The grammar must allow an EOS
  token once the answer is complete, or rows stop only at max_new_tokens. `grammar_constraint` builds one from
  `endovla_jax.rl.grammar`.

  `vocab_a` (optional, (A,) int32 ascending): every token some state allows. The functions then act on positions
  in it (`allowed_fn` -> bool[A], `advance_fn` takes a position), and the sampler computes the logits of those A
  tokens only in its loop, and the model's full-vocabulary log-probs of the chosen tokens once after it (2B: the
  LM head is a 467 MB read a step, ~7% of a batch-1 step on an H200).
  """
  table: Any
  start_b: Array
  allowed_fn: Callable[[Any, Array], Array] = struct.field(pytree_node=False)
  advance_fn: Callable[[Any, Array, Array], Array] = struct.field(pytree_node=False)
  vocab_a: Array | None = None


def grammar_constraint(answer_grammar: grammar.Grammar, prompt_types: Sequence[str | int], *,
                       over_alphabet: bool = True) -> Constraint:
  """The answer-format constraint for rows of the given prompt types (names in PROMPT_TYPES or their indices).
  `over_alphabet`: on the grammar's alphabet (`Constraint.vocab_a`: the loop's logits over those tokens only;
  greedy picks the same tokens, sampling draws from the same distribution with other random numbers), else on
  the whole vocabulary."""
  index_b = [PROMPT_TYPES.index(p) if isinstance(p, str) else int(p) for p in prompt_types]
  start_b = grammar.start_state(answer_grammar, jnp.asarray(index_b, jnp.int32))
  if over_alphabet:
    return Constraint(answer_grammar.table_sa, start_b, grammar.allowed_mask, grammar.advance,
                      vocab_a=answer_grammar.vocab_a)
  return Constraint(answer_grammar.table_sv, start_b, grammar.allowed_mask, grammar.advance)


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
           eos_ids: tuple[int, ...], pad_id: int, constraint: Constraint | None = None,
           logits_fn: Callable[[Array], Array] | None = None,
           logprob_fn: Callable[[Array, Array, Array], Array] | None = None) -> SampleOutput:
  """Samples up to `config.max_new_tokens` tokens per row, given the logits after the prompt (traceable).

  `logits0_bv` are the logits at the last prompt position. Token i is drawn with `fold_in(key, i)`. The loop
  calls `step_fn` at most `decode_steps(config)` times and exits at the first chunk boundary after every row
  is finished (with `exit_check_interval=0`: exactly `decode_steps(config)` times, finished rows masked).

  With `logits_fn`, `logits0_bv` and what `step_fn` returns are features (the model's last hidden state) that
  `logits_fn` maps to logits: over the vocabulary, or with `constraint.vocab_a` over those A tokens; then
  `logprob_fn(features_bnd, tokens_bn, steps_used)` gives the model's full-vocabulary log-probs of the chosen
  tokens (those of the first `steps_used` steps), once after the loop (the features of every step are kept).
  """
  b = logits0_bv.shape[0]
  n = config.max_new_tokens
  eos_e = jnp.asarray(eos_ids, jnp.int32)
  logits_fn = logits_fn or (lambda x: x)
  vocab_a = None if constraint is None else constraint.vocab_a
  if vocab_a is not None and logprob_fn is None:
    raise ValueError("decode: a constraint over an alphabet (vocab_a) needs logprob_fn for the model's log-probs")

  def choose(i, features_bv, done_b, state_b):
    logits_bv = logits_fn(features_bv).astype(jnp.float32)
    masked_bv = logits_bv
    if constraint is not None:
      allowed_bv = jax.vmap(constraint.allowed_fn, in_axes=(None, 0))(constraint.table, state_b)
      masked_bv = jnp.where(allowed_bv, logits_bv, -jnp.inf)
    if config.min_new_tokens > 0:
      is_eos_v = jnp.isin(jnp.arange(logits_bv.shape[-1]) if vocab_a is None else vocab_a, eos_e)
      masked_bv = jnp.where(is_eos_v & (i < config.min_new_tokens), -jnp.inf, masked_bv)
    processed_bv = process_logits(masked_bv, config)
    if config.greedy:
      picked_b = jnp.argmax(processed_bv, axis=-1).astype(jnp.int32)
    else:
      picked_b = jax.random.categorical(jax.random.fold_in(key, i), processed_bv, axis=-1).astype(jnp.int32)
    live_b = ~done_b
    tokens_b = jnp.where(live_b, picked_b if vocab_a is None else vocab_a[picked_b], pad_id)
    logp_b = jnp.where(live_b, _token_logprob(logits_bv, tokens_b), 0.0) if vocab_a is None else None
    slogp_b = jnp.where(live_b, _token_logprob(processed_bv, picked_b), 0.0)
    if constraint is not None:
      next_b = jax.vmap(constraint.advance_fn, in_axes=(None, 0, 0))(constraint.table, state_b, picked_b)
      state_b = jnp.where(live_b, next_b, state_b)
    done_b = done_b | jnp.isin(tokens_b, eos_e)
    return tokens_b, logp_b, slogp_b, live_b, done_b, state_b

  def record(bufs, i, features_bv, tokens_b, logp_b, slogp_b, live_b):
    tok_bn, logp_bn, slogp_bn, mask_bn, feat_bnv = bufs
    if vocab_a is None:
      logp_bn = logp_bn.at[:, i].set(logp_b)
    else:  # the model's log-probs come after the loop, from these features
      feat_bnv = feat_bnv.at[:, i].set(features_bv)
    return (tok_bn.at[:, i].set(tokens_b), logp_bn, slogp_bn.at[:, i].set(slogp_b),
            mask_bn.at[:, i].set(live_b.astype(jnp.int32)), feat_bnv)

  # Steps run in chunks of `exit_check_interval` with a static trip count; only between chunks does the loop test
  # whether every row is done. On GPU each dynamic loop test is a device-to-host sync that stalls kernel launches.
  k = config.exit_check_interval
  slots = 1 + decode_steps(config)
  features = (b, slots) + logits0_bv.shape[1:] if vocab_a is not None else (0,)
  bufs = (jnp.full((b, slots), pad_id, jnp.int32), jnp.zeros((b, slots), jnp.float32),
          jnp.zeros((b, slots), jnp.float32), jnp.zeros((b, slots), jnp.int32),
          jnp.zeros(features, logits0_bv.dtype))
  state0_b = (jnp.zeros((b,), jnp.int32) if constraint is None
              else jnp.broadcast_to(jnp.asarray(constraint.start_b, jnp.int32), (b,)))
  tokens_b, logp_b, slogp_b, live_b, done_b, state_b = choose(0, logits0_bv, jnp.zeros((b,), bool), state0_b)
  bufs = record(bufs, 0, logits0_bv, tokens_b, logp_b, slogp_b, live_b)

  def step(i, carry):
    tokens_b, done_b, state_b, cache, bufs = carry
    features_bv, cache = step_fn(cache, tokens_b, i)
    # Steps past max_new_tokens (the tail of the last chunk) count as finished: masked out, sliced off below.
    tokens_b, logp_b, slogp_b, live_b, done_b, state_b = choose(i, features_bv, done_b | (i >= n), state_b)
    return tokens_b, done_b, state_b, cache, record(bufs, i, features_bv, tokens_b, logp_b, slogp_b, live_b)

  def cond(carry):
    c, (_, done_b, *_) = carry
    return (c < decode_steps(config) // k) & ~jnp.all(done_b)

  def chunk(carry):
    c, inner = carry
    # Unrolled: the chunk's k steps are straight-line code, with no loop test (a host round trip on GPU) between.
    return c + 1, jax.lax.fori_loop(0, k, lambda j, inner: step(1 + c * k + j, inner), inner, unroll=True)

  inner = (tokens_b, done_b, state_b, cache, bufs)
  if k == 0:  # static bounds: a known trip count, no device-to-host test of the condition per step
    *_, bufs = jax.lax.fori_loop(1, 1 + decode_steps(config), step, inner)
  else:
    _, (*_, bufs) = jax.lax.while_loop(cond, chunk, (jnp.asarray(0, jnp.int32), inner))
  tok_bn, logp_bn, slogp_bn, mask_bn = (x[:, :n] for x in bufs[:4])
  if vocab_a is not None:  # up to the last step any row used (the loop may have ended early)
    logp_bn = jnp.where(mask_bn > 0, logprob_fn(bufs[4][:, :n], tok_bn, jnp.max(jnp.sum(mask_bn, axis=1))), 0.0)
  finished_b = jnp.any(jnp.isin(tok_bn, eos_e) & (mask_bn > 0), axis=1)
  return SampleOutput(tok_bn, logp_bn, slogp_bn, mask_bn, finished_b)


def decode_steps(config: SamplingConfig) -> int:
  """How many times `decode` may call `step_fn` (max_new_tokens - 1, rounded up to whole chunks): a KV cache
  needs prompt length + this many slots."""
  k = config.exit_check_interval
  if k == 0:
    return config.max_new_tokens - 1
  return -(-(config.max_new_tokens - 1) // k) * k


# --- Qwen2-VL ------------------------------------------------------------------------------------------------

_BATCH_KEYS = ("input_ids_bt", "attention_mask_bt", "position_ids_3bt", "pixel_values_np", "image_pos_hw_n2",
               "image_segment_n")
_IMAGE_KEYS = _BATCH_KEYS[2:]


class Sampler:
  """A Qwen2-VL model bound to a `SamplingConfig`: `sampler(batch, key)` -> `SampleOutput`.

  The model is split once; its state is kept as a flat list of arrays so a call costs one jit dispatch (an
  `nnx.State` pytree of a few hundred variables takes milliseconds to flatten, a GraphDef tens of milliseconds
  to hash). Pass `state=` to sample from new weights of the same structure (e.g. after a GRPO update).

  With a `sharding.ShardingPlan`, the weights are placed by its parameter rules (a `state=` passed later must
  already be placed, e.g. the training state), each batch is split by rows over the data axes, and the model's
  activation constraints (KV cache by rows) apply: a batch whose size does not divide them runs replicated.

  `pack_weights` (one device) cuts the host's per-argument dispatch cost (~1.3 ms a call for the 2B's ~730 weight
  arrays on an H100 host, session 7) by stacking arrays of equal shape and dtype into one each (`pack_leaves`),
  sliced back apart inside the jit: `"vectors"` packs the 1-D ones (biases, norm scales: ~400 of the 2B's, read
  by fused elementwise kernels), `"all"` every one, e.g. the 28 layers' q_proj kernels (~30 arrays a call),
  which is free only where XLA hands each slice to its GEMM in place. The stacks are a second copy of what they
  hold. Calls with `state=` run unpacked. The default `"auto"` is `"vectors"` on one device and `"none"` with a
  plan: on an H200, 2B batch 1 went from 25.9 to 27.3 frames/s at 20 tokens and from 54.4 to 58.6 at 6 (host
  dispatch 4.9 -> 2.4-3.5 ms), batch 64 unchanged (219 / 217); `"all"` runs the prefill ~2 ms slower
  (benchmarks/RESULTS.md, session 38).

  `vision_call`: `"joint"` runs the vision tower inside the one call; `"ahead"` (one device) runs it as a jitted
  call of its own, dispatched first with the tower's weights only, so the host dispatches the decoder's call (the
  other weights) while the device runs the tower: the device starts on a frame sooner (same values). The default
  `"auto"` is `"ahead"` on one device and `"joint"` with a plan: on an H200, 2B batch 1 went from 27.0 to 28.3
  frames/s at 20 tokens and from 59.4 to 64.7 at 6 (benchmarks/RESULTS.md, session 48).

  `mlp_copies`: `"transposed"` (one device) keeps an (N, K) copy of every decoder MLP kernel, which batch 1's fused
  decode step streams with `decode_kernels.gemv_nk` (two kernels a layer instead of XLA's four; the MLP's weights
  twice in memory: +2.3 GB for the 2B, +11.4 GB for the 7B). The default `"auto"` takes it where that step runs
  with XLA's MLP (`takes_transposed_mlp`: a 16-bit model on a GPU, decode_kernels.NK_MLP on): on an H200, 2B batch 1
  went from 28.5 to 30.0-30.1 frames/s at 20 tokens and from 65.3-65.5 to 67.3 at 6, 7B from 10.2 to 10.6 at 20
  (benchmarks/RESULTS.md, session 61). Calls with `state=` run without the copies (new weights have none).

  On one device the batch's small host (numpy) arrays are placed through `DeviceCopies`: an array whose contents
  the sampler placed lately is not copied to the device again (a closed loop sends the same prompt, mask and
  image layout every step; only the pixels change, and they are large, so they are always copied).
  """

  def __init__(self, model: nnx.Module | tuple[nnx.GraphDef, nnx.State], config: SamplingConfig,
               plan: sharding.ShardingPlan | None = None, *, pack_weights: str = "auto", vision_call: str = "auto",
               mlp_copies: str = "auto"):
    graphdef, state = model if isinstance(model, tuple) else nnx.split(model)
    self.graphdef, self.config, self.plan = graphdef, config, plan
    if plan is not None:
      state = plan.put_state(state)
    leaves, self._treedef = jax.tree.flatten(state)
    switches = decode_kernels.switch_state()  # the fused kernels' trace-time switches: one jit per setting
    self._fn = _generate_fn(graphdef, self._treedef, config, plan, None, switches)
    if mlp_copies not in MLP_COPIES:
      raise ValueError(f"Sampler: mlp_copies={mlp_copies!r}, expected one of {MLP_COPIES}")
    if plan is not None and mlp_copies == "transposed":
      raise ValueError("Sampler: mlp_copies='transposed' is for one device (batch 1's fused decode step)")
    text_model = nnx.merge(graphdef, state).language_model if plan is None and mlp_copies != "none" else None
    if mlp_copies == "auto":
      mlp_copies = "transposed" if text_model is not None and takes_transposed_mlp(text_model) else "none"
    self.mlp_copies = mlp_copies
    mlp_nk = mlp_transposed(text_model) if mlp_copies == "transposed" else []
    nk_layers = len(mlp_nk) // 3
    self._bound = (self._fn, leaves)  # what a call without `state=` runs: the function and its weights
    if nk_layers:
      self._bound = (_generate_fn(graphdef, self._treedef, config, plan, None, switches, None, nk_layers),
                     leaves + mlp_nk)
    self._vision = None  # with vision_call="ahead": the tower's function and weights
    self._copies = DeviceCopies() if plan is None and DEVICE_COPIES else None
    if pack_weights not in PACK_WEIGHTS:
      raise ValueError(f"Sampler: pack_weights={pack_weights!r}, expected one of {PACK_WEIGHTS}")
    if vision_call not in VISION_CALLS:
      raise ValueError(f"Sampler: vision_call={vision_call!r}, expected one of {VISION_CALLS}")
    if pack_weights == "auto":
      pack_weights = "vectors" if plan is None else "none"
    if vision_call == "auto":
      vision_call = "ahead" if plan is None else "joint"
    self.pack_weights, self.vision_call = pack_weights, vision_call  # the forms in use ("auto" resolved)
    if plan is not None and (pack_weights != "none" or vision_call != "joint"):
      raise ValueError("Sampler: pack_weights and vision_call='ahead' are for one device (the stacks and the "
                       "split calls would need their own shardings)")
    if pack_weights == "none" and vision_call == "joint":
      return

    def pack(leaves):  # the sampler holds the stacks only (the caller's model keeps its own copy of the weights)
      return (leaves, None) if pack_weights == "none" else pack_leaves(leaves, 1 if pack_weights == "vectors" else None)

    if vision_call == "joint":
      stacks, packing = pack(leaves)
      self._bound = (_generate_fn(graphdef, self._treedef, config, None, packing, switches, None, nk_layers),
                     stacks + mlp_nk)
      return

    def abstract(treedef, leaves):  # each call's model: its own part of the state as arrays, the other as shapes
      return treedef, tuple(jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves)

    (vision_leaves, vision_treedef), (rest_leaves, rest_treedef) = (
        jax.tree.flatten(part) for part in nnx.split_state(state, nnx.PathContains("visual"), ...))
    stacks, packing = pack(vision_leaves)
    self._vision = (_vision_fn(graphdef, vision_treedef, packing, abstract(rest_treedef, rest_leaves), switches),
                    stacks)
    stacks, packing = pack(rest_leaves)
    self._bound = (_generate_fn(graphdef, rest_treedef, config, None, packing, switches,
                                abstract(vision_treedef, vision_leaves), nk_layers), stacks + mlp_nk)

  @property
  def jitted(self):
    """The jitted function a call without `state=` runs (shared by samplers of one model graph, config and
    packing; its `_cache_size()` counts the compiled shape buckets)."""
    return self._bound[0]

  def __call__(self, batch: dict[str, Any], key: Array, *, constraint: Constraint | None = None,
               state: nnx.State | None = None) -> SampleOutput:
    """Samples completions for a left-padded prompt batch.

    `batch` holds `input_ids_bt`, `attention_mask_bt` and, with images, `position_ids_3bt` (from
    `rope.get_rope_index`), `pixel_values_np`, `image_pos_hw_n2`, `image_segment_n` (see `qwen2vl`), plus
    optionally the host `image_grid_thw`; other keys are ignored. Host (numpy) masks are checked for left padding.
    """
    fn, leaves = self._bound
    arrays, n_images = _device_arrays(batch, self.plan, self._copies), uniform_image_count(batch)
    if state is not None:  # new weights run unpacked (and joint): stacking them on every call would copy them all
      fn, (leaves, treedef) = self._fn, jax.tree.flatten(state)
      if treedef != self._treedef:
        raise ValueError("Sampler: `state` does not have the structure of the model the sampler was built with")
    elif (images := self._tower_inputs(arrays)) is not None:
      vision_fn, vision_leaves = self._vision
      arrays["image_embeds_md"] = vision_fn(vision_leaves, images, n_images)  # dispatched, not awaited
    return fn(leaves, arrays, key, constraint, n_images, is_unpadded(batch))

  def _tower_inputs(self, arrays: dict[str, Any]) -> dict[str, Any] | None:
    """With the tower as a call ahead (vision_call="ahead") and images in the batch: its inputs, taken out of
    `arrays` (the decoder's call gets the tower's output instead); else None."""
    if self._vision is None or "pixel_values_np" not in arrays:
      return None
    return {k: arrays.pop(k) for k in _VISION_KEYS}

  def lower(self, batch: dict[str, Any], key: Array, *, constraint: Constraint | None = None,
            as_arg: Callable[[Any], Any] = lambda x: x) -> dict[str, jax.stages.Lowered]:
    """The jitted calls one `sampler(batch, key)` makes, lowered for its shapes and not run: {"vision": the
    tower's call (vision_call="ahead" with images), "generate": prefill + decode}. `as_arg` maps each array
    argument (weights, batch arrays, key; the tower's output as a jax.ShapeDtypeStruct) to what the lowering
    sees, e.g. a ShapeDtypeStruct placed on a compile-only device (`benchmarks/deviceless_hlo.py`). The weights
    may be abstract too (a Sampler made from `nnx.eval_shape`'s state)."""
    fn, leaves = self._bound
    arrays, n_images = _batch_arrays(batch), uniform_image_count(batch)
    args = lambda tree: jax.tree.map(as_arg, tree)  # noqa: E731
    lowered = {}
    if (images := self._tower_inputs(arrays)) is not None:
      vision_fn, vision_leaves = self._vision
      lowered["vision"] = vision_fn.lower(args(vision_leaves), args(images), n_images)
      arrays["image_embeds_md"] = lowered["vision"].out_info
    lowered["generate"] = fn.lower(args(leaves), args(arrays), args(key), constraint, n_images, is_unpadded(batch))
    return lowered


def generate(model: nnx.Module | tuple[nnx.GraphDef, nnx.State], batch: dict[str, Any], key: Array,
             config: SamplingConfig, *, constraint: Constraint | None = None) -> SampleOutput:
  """One-off `Sampler(model, config)(batch, key)`; build a `Sampler` once on hot paths."""
  return Sampler(model, config)(batch, key, constraint=constraint)


# Whether the prefill's last decoder layer runs past its cache write on the last token only (`TextModel`'s
# last_only; the loop needs that token's hidden state alone): ~1/28 of the decoder prefill's FLOPs at 2B and 7B (28
# layers). H100, session 52: 7B 64 x 20 95.2 -> 96.7 frames/s (latency.py, same tokens). Read at trace time
# (decode-kernel switch "prefillall": every token through the last layer, as before session 52).
PREFILL_LAST_ONLY = True


# Whether a Sampler on one device places its batches through `DeviceCopies` (read when a Sampler is made;
# decode-kernel switch "nocopies" turns it off, e.g. `latency.py --decode-kernels auto,auto+nocopies`). On an H200
# (session 52, `host_overhead.py`): placing latency.py's batch 0.287 -> 0.098 ms; end to end at 2B 1 x 6 within the
# noise (in process: 63.3 / 64.0 frames/s without, 63.0 / 64.9 with).
DEVICE_COPIES = True


# XLA options the sampler's programs compile with (`jax.jit(compiler_options=...)`), as (name, value) pairs: read when a
# Sampler is made, switch values (hashable: they key the jitted functions). VISION_XLA_OPTIONS apply to the vision
# tower's call alone (vision_call="ahead"), after XLA_OPTIONS. Decode-kernel switch "gemmv2" sets
# xla_gpu_experimental_gemm_fusion_v2 for the tower. Why: XLA's GEMM fusion pass takes an elementwise user of a GEMM
# into the fusion's epilogue only if the user's other operands are parameters or scalars, so a pre-norm block's residual
# add (its stream comes from an earlier GEMM) stays outside: in the 2B batch-64 call each ViT layer runs one add as a
# pass of its own and its norms recompute the other. Compiled for an H100 without one (`benchmarks/deviceless_hlo.py`,
# jax 0.10.2), v2 folds all 64 of the tower's residual adds into the GEMM before them and each LayerNorm into the next
# GEMM's prologue (the norm reduced to its row statistics): 326 loop fusions -> 107 (294 -> 171 with the card's own
# kernels: Mosaic fc1 and frame attention). Which of Triton's fused GEMM or cuBLAS with the prologue split off wins per
# GEMM, the GPU's autotuner times. Switch "gemmv2all" sets it for both calls (XLA_OPTIONS); the decoder's call then
# compiles only with its rotary tables fenced (switch "ropefence", text.FENCE_ROPE_TABLES): v2 fails on M-RoPE's
# section slices otherwise. Compiled so, the decoder's call's 267 loop fusions are 184 and 81 of its GEMMs take their
# residual (213 and 54 with the card's kernels) at batch 64; at batch 1 that call fails in XLA even fenced
# ("raw_hash_map<>::at"). Timed and dropped at 2B batch 1 on an H200 (session 62, benchmarks/RESULTS.md): the tower's
# call without command buffers (xla_gpu_enable_command_buffer "", its ~420 kernels launched one by one) made prefill +
# first token 8.51 -> 12.40 ms; xla_gpu_exhaustive_tiling_search for both calls did not compile the 1 x 6 call within
# 330 s.
XLA_OPTIONS: tuple = ()
VISION_XLA_OPTIONS: tuple = ()


def compiler_options(vision: bool = False) -> dict | None:
  """`XLA_OPTIONS` (and for the tower's own call `VISION_XLA_OPTIONS`) as `jax.jit`'s compiler_options (None:
  XLA's defaults)."""
  return dict(XLA_OPTIONS + (VISION_XLA_OPTIONS if vision else ())) or None


class DeviceCopies:
  """Device copies of small host arrays, found again by their contents: `put(arrays)` places the numpy arrays of at most
  `max_bytes` that it has not placed lately (one `sharding.put_batch` for them and every other array) and hands back
  the copies of those it has. Each host-to-device copy costs the host ~0.1-0.3 ms before the sampler's call is
  dispatched, and at batch 1 the device idles until then (H100, session 18: placing latency.py's batch 0.48 ms against
  0.12 with every array already on the device). Contents are compared by a 128-bit BLAKE2 digest with the key, shape
  and dtype; the `max_entries` latest are kept. The digest costs the host ~11 us for a batch-1 frame's 6 KB of patch
  positions and ~0.6 ms for batch 64's 400 KB (this CPU), more than that copy: hence `max_bytes` (a batch-1 call's
  arrays other than the pixels are 1-7 KB each). The copies are never donated or written to, so reusing one is safe."""

  def __init__(self, max_bytes: int = 64 << 10, max_entries: int = 64):
    self.max_bytes, self.max_entries = max_bytes, max_entries
    self._copies: dict[tuple, Array] = {}  # oldest first (dicts keep insertion order)
    self.hits = self.misses = 0

  def put(self, arrays: dict[str, Any]) -> dict[str, Any]:
    placed, fresh = {}, {}
    for name, x in arrays.items():
      if not isinstance(x, np.ndarray) or x.nbytes > self.max_bytes:  # device arrays: device_put as before
        fresh[name] = (None, x)
      else:
        key = (name, x.shape, x.dtype.str, hashlib.blake2b(np.ascontiguousarray(x).data, digest_size=16).digest())
        copy = self._copies.pop(key, None)
        if copy is None:
          fresh[name] = (key, x)
          self.misses += 1
        else:
          placed[name] = self._copies[key] = copy  # back in as the latest
          self.hits += 1
    if fresh:
      # A kept copy is made from a private host copy: on a CPU, device_put may alias an aligned numpy buffer, and
      # the caller may write to its array after this call (the kept copy must keep the contents it is found by).
      copies = sharding.put_batch({name: x if key is None else np.array(x) for name, (key, x) in fresh.items()}, None)
      for name, (key, _) in fresh.items():
        placed[name] = copies[name]
        if key is not None:
          self._copies[key] = copies[name]
      while len(self._copies) > self.max_entries:
        del self._copies[next(iter(self._copies))]
    return {name: placed[name] for name in arrays}


def _device_arrays(batch: dict[str, Any], plan: sharding.ShardingPlan | None = None,
                   copies: DeviceCopies | None = None) -> dict[str, Array]:
  arrays = _batch_arrays(batch)
  return copies.put(arrays) if copies is not None and plan is None else sharding.put_batch(arrays, plan)


def _batch_arrays(batch: dict[str, Any]) -> dict[str, Any]:
  """The batch's arrays a sampler call takes, checked (keys present, host masks left-padded)."""
  for k in _BATCH_KEYS[:2]:
    if batch.get(k) is None:
      raise ValueError(f"sampler: batch needs {k!r}, got keys {sorted(batch)}")
  if batch.get("pixel_values_np") is not None and any(batch.get(k) is None for k in _IMAGE_KEYS):
    raise ValueError(f"sampler: a batch with pixel_values_np needs {_IMAGE_KEYS}, got keys {sorted(batch)}")
  mask = batch["attention_mask_bt"]
  if isinstance(mask, np.ndarray) and not mask[:, -1].all():
    bad = np.flatnonzero(mask[:, -1] == 0).tolist()
    raise ValueError(f"sampler: prompts must be left-padded; rows {bad} have attention_mask_bt[:, -1] == 0")
  return {k: batch[k] for k in _BATCH_KEYS if batch.get(k) is not None}


def is_unpadded(batch: dict[str, Any]) -> bool:
  """The batch's host (numpy) `attention_mask_bt` is all ones: its prefill can take the causal-only attention
  (`TextModel(unpadded=True)`: no mask over the cache). A device mask is not fetched to find out (False)."""
  mask = batch["attention_mask_bt"]
  return isinstance(mask, np.ndarray) and bool(mask.all())


def uniform_image_count(batch: dict[str, Any]) -> int:
  """Number of images when all have the same patch count and none are padding, else 0 (static, host side).

  Read from the host `image_grid_thw` when given, else from `image_segment_n` (a device array is fetched)."""
  if batch.get("pixel_values_np") is None:
    return 0
  n_patches = batch["pixel_values_np"].shape[0]
  grid = batch.get("image_grid_thw")
  if grid is not None:
    sizes = np.prod(np.asarray(grid).reshape(-1, 3), axis=1)
  else:
    segment_n = np.asarray(batch["image_segment_n"])
    sizes = np.bincount(segment_n[segment_n >= 0])
  if len(sizes) == 0 or (sizes != sizes[0]).any() or sizes.sum() != n_patches:
    return 0
  return len(sizes)


def encode_images(model: nnx.Module, arrays: dict[str, Array], n_images: int) -> Array:
  """Visual tokens (M, D). Same-size images run as a batch of per-image towers (attention cost N_i^2 each)
  rather than one block-diagonal N^2 attention over the whole batch, which is quadratic in the batch size.
  `n_images`: how many images of one size the patches hold (0: sizes differ, the packed layout)."""
  px_nf, pos_n2, seg_n = arrays["pixel_values_np"], arrays["image_pos_hw_n2"], arrays["image_segment_n"]
  with vision_mosaic.sampling_trace():  # a Sampler's tower: vision_mosaic.FRAME_ATTENTION="sampling" applies
    if not n_images:
      return model.encode_images(px_nf, pos_n2, seg_n)
    per = lambda x: x.reshape((n_images, x.shape[0] // n_images) + x.shape[1:])  # noqa: E731
    # The stacked layout (I, P, ...): per-image attention with no mask (also what the fused cuDNN kernel needs).
    return model.encode_images(per(px_nf), per(pos_n2), per(seg_n))


# `model_logprobs` runs the LM head on blocks of up to LOGPROB_ROWS hidden states (a (512, V) float32 block: 311 MB
# at 2B) spanning up to LOGPROB_STEPS decode steps: one read of the LM head a block instead of one a step, and the
# blocks past the last step a row used are skipped.
LOGPROB_ROWS = 512
LOGPROB_STEPS = 8


def model_logprobs(model, hidden_bnd: Array, tokens_bn: Array, steps_used: Array | int | None = None) -> Array:
  """The model's log-softmax over the whole vocabulary at `tokens_bn`, from the hidden states that produced them:
  (B, N), zeros from step `steps_used` (default N) on."""
  b, n, d = hidden_bnd.shape
  steps = max(1, min(n, LOGPROB_STEPS, LOGPROB_ROWS // b))
  blocks = -(-n // steps)
  pad = blocks * steps - n
  h_kbsd = jnp.pad(hidden_bnd, ((0, 0), (0, pad), (0, 0))).reshape(b, blocks, steps, d).swapaxes(0, 1)
  tok_kbs = jnp.pad(tokens_bn, ((0, 0), (0, pad))).reshape(b, blocks, steps).swapaxes(0, 1)
  used = n if steps_used is None else steps_used

  def block(args):
    k, h_bsd, tok_bs = args

    def logprobs(h_bsd, tok_bs):
      logits_bsv = model.logits(h_bsd).astype(jnp.float32)
      picked_bs = jnp.take_along_axis(logits_bsv, tok_bs[..., None], axis=-1)[..., 0]
      return picked_bs - jax.nn.logsumexp(logits_bsv, axis=-1)

    return jax.lax.cond(k * steps < used, logprobs, lambda h, t: jnp.zeros(t.shape, jnp.float32), h_bsd, tok_bs)

  out_kbs = jax.lax.map(block, (jnp.arange(blocks), h_kbsd, tok_kbs))
  return out_kbs.swapaxes(0, 1).reshape(b, blocks * steps)[:, :n]


PACK_WEIGHTS = ("auto", "none", "vectors", "all")  # Sampler(pack_weights=...)
MLP_COPIES = ("auto", "none", "transposed")  # Sampler(mlp_copies=...)
CACHE_LAYOUTS = ("per_layer", "stacked")  # SamplingConfig.cache_layout
VISION_CALLS = ("auto", "joint", "ahead")  # Sampler(vision_call=...)
_VISION_KEYS = ("pixel_values_np", "image_pos_hw_n2", "image_segment_n")


@dataclasses.dataclass(frozen=True)
class Packing:
  """Where each weight leaf sits among `pack_leaves`' stacks (static, hashable: part of the compile key).
  Leaf i is `stacks[stack_i[i]][row_i[i]]`, or the whole `stacks[stack_i[i]]` where `row_i[i]` is -1."""
  stack_i: tuple[int, ...]
  row_i: tuple[int, ...]


def pack_leaves(leaves: Sequence[Array], max_ndim: int | None = None) -> tuple[list[Array], Packing]:
  """Stacks the arrays of equal shape and dtype (of at most `max_ndim` dimensions) along a new leading axis (a
  copy); the others stay as they are."""
  groups: dict[tuple, list[int]] = {}
  for i, x in enumerate(leaves):
    packable = max_ndim is None or x.ndim <= max_ndim
    groups.setdefault((tuple(x.shape), jnp.dtype(x.dtype)) if packable else ("alone", i), []).append(i)
  stacks, stack_i, row_i = [], [0] * len(leaves), [-1] * len(leaves)
  for members in groups.values():
    for r, i in enumerate(members):
      stack_i[i], row_i[i] = len(stacks), (r if len(members) > 1 else -1)
    stacks.append(_stacked([leaves[i] for i in members]) if len(members) > 1 else leaves[members[0]])
  return stacks, Packing(tuple(stack_i), tuple(row_i))


def _stacked(xs: list) -> Any:
  """jnp.stack of arrays; of abstract arrays (jax.ShapeDtypeStruct: `Sampler.lower` of abstract weights), the
  stack's shape and dtype."""
  if isinstance(xs[0], jax.ShapeDtypeStruct):
    return jax.ShapeDtypeStruct((len(xs), *xs[0].shape), xs[0].dtype)
  return jnp.stack(xs)


def unpack_leaves(stacks: Sequence[Array], packing: Packing) -> list[Array]:
  """`pack_leaves`' inverse, inside the jit. Free only where XLA feeds each static slice to its consumer in place
  rather than copying it out first (`benchmarks/gemv_forms.py --forms rows2,stacked` tells, per card); each row is
  noted for the decode step's kernels, which read it from its stack in place (`decode_kernels.rows_of_stacks`)."""
  leaves = []
  for s, r in zip(packing.stack_i, packing.row_i):
    leaves.append(stacks[s] if r < 0 else stacks[s][r])
    if r >= 0:
      decode_kernels.note_row(leaves[-1], stacks[s], r)
  return leaves


def _reading_stacks(run: Callable) -> Callable:
  """`run` traced within `decode_kernels.rows_of_stacks` (the rows `unpack_leaves` notes stay known to the end)."""
  @functools.wraps(run)
  def traced(*args, **kwargs):
    with decode_kernels.rows_of_stacks():
      return run(*args, **kwargs)
  return traced


def _merged(graphdef: nnx.GraphDef, treedef: Any, leaves: Sequence[Array], packing: Packing | None,
            absent: tuple | None) -> nnx.Module:
  """The model inside a jit from its (packed) weight leaves; `absent` = (treedef, abstract leaves) of the part of
  the state this call does not get (`Sampler(vision_call="ahead")`): shapes only, never read."""
  if packing is not None:
    leaves = unpack_leaves(leaves, packing)
  states = [jax.tree.unflatten(treedef, leaves)]
  if absent is not None:
    states.append(jax.tree.unflatten(absent[0], absent[1]))
  model = nnx.merge(graphdef, *states)
  model.eval()  # LoRA dropout off: sampling is inference (the merged copy is local to this trace)
  return model


def _mlp_linears(text_model: nnx.Module) -> list:
  """Each decoder layer's MLP Linears (gate, up, down), flat: the order of `mlp_transposed`'s copies."""
  return [lin for layer in text_model.layers for lin in (layer.mlp.gate_proj, layer.mlp.up_proj, layer.mlp.down_proj)]


def takes_transposed_mlp(text_model: nnx.Module) -> bool:
  """Whether batch 1's decode step of this decoder would read `mlp_transposed` copies: decode_kernels.NK_MLP on and
  the model's one-row step the fused Pallas kernels with XLA's MLP ("pallas_attention": "auto" on a GPU for a
  16-bit model; no active LoRA adapter, no sharding plan: `decode_kernels.supports`)."""
  return (decode_kernels.NK_MLP and text_model.decode_kernels_in_use() == "pallas_attention"
          and decode_kernels.supports(text_model, 1, 1))


def mlp_transposed(text_model: nnx.Module) -> list[Array]:
  """The decoder's MLP kernels (`_mlp_linears`) as (N, K) copies in the compute dtype (`decode_kernels.NK_MLP`)."""
  def transposed(lin):  # in the layer's compute dtype, as its XLA GEMM reads it
    kernel = lin.kernel.value
    if isinstance(kernel, jax.ShapeDtypeStruct):  # abstract weights (`Sampler.lower`): the copy's shape and dtype
      return jax.ShapeDtypeStruct(kernel.shape[::-1], lin.dtype)
    return jnp.transpose(kernel).astype(lin.dtype)

  return [transposed(lin) for lin in _mlp_linears(text_model)]


def _noting_transposed(model: nnx.Module, mlp_nk: Sequence[Array]) -> None:
  """Notes each (N, K) copy of `mlp_transposed` against the merged model's own kernel (the decode step reads it)."""
  for lin, kernel_nk in zip(_mlp_linears(model.language_model), mlp_nk, strict=True):
    decode_kernels.note_transposed(lin.kernel[...], kernel_nk)


@functools.cache
def _vision_fn(graphdef: nnx.GraphDef, treedef: Any, packing: Packing | None, absent: tuple, switches: tuple = ()):
  """The jitted vision tower (`Sampler(vision_call="ahead")`): its weights and the batch's patches -> (M, D).
  `switches` keys the cache as `_generate_fn`'s does (the ViT's attention reads some: vitpallas, vitwgmma,
  vitcudnn)."""

  def run(leaves, images, n_images):
    return encode_images(_merged(graphdef, treedef, leaves, packing, absent), images, n_images)

  return jax.jit(run, static_argnums=2, compiler_options=compiler_options(vision=True))


@functools.cache
def _generate_fn(graphdef: nnx.GraphDef, treedef: Any, config: SamplingConfig,
                 plan: sharding.ShardingPlan | None = None, packing: Packing | None = None, switches: tuple = (),
                 absent: tuple | None = None, nk_layers: int = 0):
  """The jitted prefill + decode for one model graph and sampling config (jit specialises on shapes). With a
  `Packing` the weights come as `pack_leaves`' stacks; with `absent` (the vision tower's abstract state) they
  lack the tower's, whose output then comes as `arrays["image_embeds_md"]`. `switches`
  (`decode_kernels.switch_state()` when the Sampler was made) only keys the cache: a step traced under other
  switches is another function (one compiled with other `XLA_OPTIONS`, read here, too). With `nk_layers` the
  weights end with that many layers' `mlp_transposed` copies."""

  def run(leaves, arrays, key, constraint, n_images, unpadded):
    mlp_nk = leaves[len(leaves) - 3 * nk_layers:]
    model = _merged(graphdef, treedef, leaves[:len(leaves) - 3 * nk_layers], packing, absent)
    if nk_layers:
      _noting_transposed(model, mlp_nk)
    cfg = model.cfg
    ids_bt, mask_bt = arrays["input_ids_bt"].astype(jnp.int32), arrays["attention_mask_bt"].astype(jnp.int32)
    b, t = ids_bt.shape
    pos_3bt = arrays.get("position_ids_3bt")
    pos_3bt = text_position_ids(mask_bt) if pos_3bt is None else pos_3bt.astype(jnp.int32)
    # Later tokens continue after the prompt's largest position: pos = n_valid + delta + j (transformers).
    delta_b = jnp.max(pos_3bt, axis=(0, 2)) + 1 - jnp.sum(mask_bt, axis=1)
    text_model = model.language_model
    slots = text_model.decode_cache_slots(b, t + decode_steps(config))
    cache = init_cache(cfg.text, b, slots, dtype=cfg.compute_dtype, rope_delta_b=delta_b,
                       per_layer=config.cache_layout == "per_layer" and not text_model.pallas_step_runs(b, 1))
    image_embeds_md = arrays.get("image_embeds_md")
    if "pixel_values_np" in arrays:
      image_embeds_md = encode_images(model, arrays, n_images)
    x_btd = model.embed(ids_bt, image_embeds_md)
    hidden_btd, cache = model.decode(x_btd, mask_bt, pos_3bt, kv_cache=cache, cache_index=0, unpadded=unpadded,
                                     last_only=PREFILL_LAST_ONLY)
    ones_b1 = jnp.ones((b, 1), jnp.int32)

    def step_fn(cache, tokens_b, i):
      x_b1d = model.embed(tokens_b[:, None])
      hidden_b1d, cache = model.decode(x_b1d, ones_b1, kv_cache=cache, cache_index=t + i - 1)
      return hidden_b1d[:, 0], cache

    logits_fn, logprob_fn = model.logits, None
    if constraint is not None and constraint.vocab_a is not None:  # the loop's logits over the alphabet only
      rows_ad = model.output_rows(constraint.vocab_a)  # gathered once, here; None: a LoRA'd LM head
      logits_fn = (functools.partial(model.logits_at, rows_ad=rows_ad) if rows_ad is not None else
                   lambda h_bd: jnp.take(model.logits(h_bd), constraint.vocab_a, axis=-1))
      logprob_fn = functools.partial(model_logprobs, model)
    return decode(step_fn, hidden_btd[:, -1], cache, key, config, eos_ids=tuple(cfg.eos_token_ids),
                  pad_id=cfg.pad_token_id, constraint=constraint, logits_fn=logits_fn, logprob_fn=logprob_fn)

  return jax.jit(sharding.with_plan(_reading_stacks(run), plan), static_argnums=(4, 5),
                 compiler_options=compiler_options())
