"""Pure loss functions and the jitted update steps of SFT and GRPO.

State is split once (`nnx.split(model, trainable_filter, nnx.RngState, ...)`) into the trainable part (adapters,
or every weight under full fine-tuning), the RNG streams (LoRA dropout) and the frozen rest. The steps are jitted
over (trainable, opt_state, rng, frozen, batch) with the trainable state and optimizer state donated; frozen base
weights are inputs only, so they can never receive an update, and the optimizer never sees them.
A step whose loss or gradient is not finite leaves the state untouched and reports `skipped = 1`.

Scale-out: given a `ShardingPlan` (endovla_jax.sharding), a step constrains the batch to its row sharding and the
gradients, new parameters and optimizer state to the parameters' rule shardings, and the model's activation
constraints apply; place the inputs with `plan.put_state` / `plan.put_batch` first. Without a plan the step is
the single-device computation.
"""

from __future__ import annotations

import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from endovla_jax import sharding
from endovla_jax.rl import grpo

Array = jax.Array
MODEL_KEYS = ("input_ids_bt", "attention_mask_bt", "pixel_values_np", "image_pos_hw_n2", "image_segment_n",
              "position_ids_3bt", "vision_features_np")


def next_token_logprobs(model, batch: dict[str, Array]) -> Array:
  """log p(x_{t+1} | x_<=t) for every position t of the batch (B, T-1), in fp32.

  With `target_pos_bk` in the batch (e.g. a GRPO completion, `assemble_sequences`) only those positions go through
  the LM head and the others are 0: callers mask them out."""
  if "target_pos_bk" in batch:
    pos_bk = batch["target_pos_bk"]
    b, t = batch["input_ids_bt"].shape
    return jnp.zeros((b, t - 1), jnp.float32).at[jnp.arange(b)[:, None], pos_bk].set(
        target_logprobs(model, batch, pos_bk))
  logits_btv = model(**{k: batch[k] for k in MODEL_KEYS if k in batch})
  logp_btv = jax.nn.log_softmax(logits_btv[:, :-1].astype(jnp.float32), axis=-1)
  return jnp.take_along_axis(logp_btv, batch["input_ids_bt"][:, 1:, None], axis=-1)[..., 0]


def target_hidden(model, batch: dict[str, Array], pos_bk: Array) -> Array:
  """The last decoder layer's (normed) hidden states (B, K, D) at the positions t of `pos_bk`."""
  hidden_btd, _ = model.hidden_states(**{k: batch[k] for k in MODEL_KEYS if k in batch})
  return jnp.take_along_axis(hidden_btd, pos_bk[..., None], axis=1)


def hidden_logprobs(model, hidden_bkd: Array, batch: dict[str, Array], pos_bk: Array) -> Array:
  """log p(x_{t+1} | x_<=t) from the hidden states at the positions t of `pos_bk`, in fp32."""
  logp_bkv = jax.nn.log_softmax(model.logits(hidden_bkd).astype(jnp.float32), axis=-1)
  next_bk = jnp.take_along_axis(batch["input_ids_bt"], pos_bk + 1, axis=1)
  return jnp.take_along_axis(logp_bkv, next_bk[..., None], axis=-1)[..., 0]


def target_logprobs(model, batch: dict[str, Array], pos_bk: Array) -> Array:
  """log p(x_{t+1} | x_<=t) at the positions t of `pos_bk` (B, K), in fp32: logits only where they are scored."""
  return hidden_logprobs(model, target_hidden(model, batch, pos_bk), batch, pos_bk)


def answer_cross_entropy(logp_bk: Array, mask_bk: Array) -> Array:
  """Mean negative log-likelihood over the scored answer tokens."""
  mask = mask_bk.astype(jnp.float32)
  return -(logp_bk * mask).sum() / jnp.maximum(mask.sum(), 1.0)


def sft_loss(model, batch: dict[str, Array]) -> tuple[Array, dict[str, Array]]:
  """Cross-entropy on answer tokens only (the processor's loss mask), averaged over answer tokens.

  With `target_pos_bk` / `target_mask_bk` in the batch (`train.data.target_positions`) only the answer
  positions go through the LM head; the loss is the same."""
  if "target_pos_bk" in batch:
    logp, mask = target_logprobs(model, batch, batch["target_pos_bk"]), batch["target_mask_bk"]
  else:
    logp, mask = next_token_logprobs(model, batch), batch["loss_mask_bt"][:, 1:]
  return answer_cross_entropy(logp, mask), {"answer_tokens": mask.astype(jnp.float32).sum()}


def grpo_loss(model, batch: dict[str, Array], *, beta: float, eps_low: float, eps_high: float | None,
              aggregation: str, max_completion_length: int) -> tuple[Array, dict[str, Array]]:
  """GRPO loss over the completion tokens of `batch` (prompt + completion sequences, right after rollout).

  batch: model arrays over the full sequences, `completion_mask_bt` (1 at completion tokens, aligned with the
  next-token log-probs, i.e. shape (B, T-1)), `advantages_b`, `ref_logp_bt` and optionally `old_logp_bt`.
  """
  logp_bt = next_token_logprobs(model, batch)
  return grpo.grpo_token_loss(logp_bt, batch.get("old_logp_bt"), batch.get("ref_logp_bt"), batch["advantages_b"],
                              batch["completion_mask_bt"], eps_low=eps_low, eps_high=eps_high, beta=beta,
                              aggregation=aggregation, max_completion_length=max_completion_length)


def make_update_step(graphdef: nnx.GraphDef, tx: optax.GradientTransformation,
                     loss_fn: Callable[..., tuple[Array, dict[str, Array]]],
                     plan: sharding.ShardingPlan | None = None):
  """step(trainable, opt_state, rng, frozen, batch) -> (trainable, opt_state, rng, metrics), jitted, donating
  the trainable and optimizer state; sharded by `plan` when given (see the module docstring)."""

  def step(trainable, opt_state, rng, frozen, batch):
    batch = sharding.constrain_batch(batch)

    def f(tr):
      model = nnx.merge(graphdef, tr, rng, frozen)
      loss, aux = loss_fn(model, batch)
      return loss, (aux, nnx.state(model, nnx.RngState))

    (loss, (aux, new_rng)), grads = jax.value_and_grad(f, has_aux=True)(trainable)
    grad_norm = optax.tree_utils.tree_norm(grads)
    ok = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
    grads = sharding.constrain_state(jax.tree.map(lambda g: jnp.where(ok, g, 0.0), grads))
    updates, new_opt = tx.update(grads, opt_state, trainable)
    new_tr = optax.apply_updates(trainable, updates)
    keep = lambda new, old: jax.tree.map(lambda n, o: jnp.where(ok, n, o), new, old)
    metrics = {"loss": loss, "grad_norm": grad_norm, "skipped": 1 - ok.astype(jnp.int32), **aux}
    new_tr, new_opt = sharding.constrain_state((keep(new_tr, trainable), keep(new_opt, opt_state)))
    return new_tr, new_opt, new_rng, metrics

  return jax.jit(sharding.with_plan(step, plan), donate_argnums=(0, 1))


@functools.partial(jax.jit, static_argnums=(0,), static_argnames=("plan",))
def sequence_logprobs(graphdef: nnx.GraphDef, state: tuple, batch: dict[str, Array],
                      plan: sharding.ShardingPlan | None = None) -> Array:
  """Next-token log-probs (B, T-1) under `nnx.merge(graphdef, *state)` (no gradient): the GRPO reference
  policy (the adapters-off graphdef over the same state) and the old policy for mu > 1; sharded by `plan`."""
  with sharding.activate(plan):
    batch = sharding.constrain_batch(batch)
    return jax.lax.stop_gradient(next_token_logprobs(nnx.merge(graphdef, *state), batch))


def make_optimizer(lr: float, schedule: str, total_steps: int, *, warmup_steps: int = 0, weight_decay: float = 0.0,
                   b1: float = 0.9, b2: float = 0.999, grad_clip: float = 0.0
                   ) -> tuple[optax.GradientTransformation, Callable[[Any], Array]]:
  """AdamW with the phase's schedule (linear decay to 0 as the paper, cosine, or constant) and optional clipping."""
  decay_steps = max(total_steps - warmup_steps, 1)
  if schedule == "linear":
    main = optax.linear_schedule(lr, 0.0, decay_steps)
  elif schedule == "cosine":
    main = optax.cosine_decay_schedule(lr, decay_steps)
  elif schedule == "constant":
    main = optax.constant_schedule(lr)
  else:
    raise ValueError(f"unknown schedule {schedule!r}; expected linear, cosine or constant")
  sched = optax.join_schedules([optax.linear_schedule(0.0, lr, warmup_steps), main], [warmup_steps]) \
      if warmup_steps > 0 else main
  parts = [optax.clip_by_global_norm(grad_clip)] if grad_clip and grad_clip > 0 else []
  parts.append(optax.adamw(sched, b1=b1, b2=b2, weight_decay=weight_decay))
  return optax.chain(*parts), sched
