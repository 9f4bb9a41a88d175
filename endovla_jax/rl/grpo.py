"""GRPO math (paper eq. 3-4, with the defaults of VLM-R1, the tool the paper trained with).

The paper writes the advantage as A = R - V(s) with a learned value function; GRPO (and VLM-R1) has no value
network: the baseline is the mean reward of the G completions sampled for the same prompt, optionally scaled by
their standard deviation. We follow GRPO. The paper's KL term KL[pi_old || pi] is, as in VLM-R1, the k3 estimator
of KL[pi || pi_ref] against the reference policy (the backbone with adapters off), computed per sampled token.

Per token t of completion i:
  ratio  = exp(logp_new - logp_old)
  pg     = -min(ratio * A_i, clip(ratio, 1 - eps_low, 1 + eps_high) * A_i)
  loss   = pg + beta * k3(logp_new, logp_ref)
aggregated over the completion mask as sequence-mean then batch-mean ('grpo', VLM-R1/TRL default), token-mean
over the batch ('dapo'), or sum / (B * max_completion_length) ('dr_grpo').
With mu = 1 (one update per rollout batch) logp_old is logp_new without gradient: the ratio is exactly 1 and the
loss value sits near 0 (plus the KL), while its gradient is the policy gradient - watch rewards, not the loss.
"""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp

Array = jax.Array

AdvantageScale = Literal["group", "batch", "none"]
Aggregation = Literal["grpo", "dapo", "dr_grpo"]


def group_advantages(rewards: Array, group_size: int | None = None, *, scale: AdvantageScale = "group",
                     eps: float = 1e-4) -> Array:
  """(r - mean of its group) / (std + eps), same shape as `rewards`.

  rewards: (B, G) with one row per prompt, or flat (B * G,) with `group_size` consecutive samples per prompt.
  scale: 'group' divides by the group's std (Bessel-corrected, as torch's default), 'batch' by the std of all
  rewards in the batch, 'none' (Dr. GRPO) only subtracts the group mean.
  """
  rewards = jnp.asarray(rewards)
  if group_size is None:
    if rewards.ndim != 2:
      raise ValueError(f"rewards of shape {rewards.shape}: expected (B, G), or flat (B*G,) with group_size")
    r_bg = rewards
  else:
    if rewards.ndim != 1 or rewards.shape[0] % group_size:
      raise ValueError(f"rewards of shape {rewards.shape}: expected flat (B*G,) with G = group_size = {group_size}")
    r_bg = rewards.reshape(-1, group_size)
  centered = r_bg - r_bg.mean(axis=-1, keepdims=True)
  if scale == "group":
    if r_bg.shape[-1] < 2:
      raise ValueError(f"scale='group' needs a group size >= 2 for the Bessel-corrected std, got {r_bg.shape[-1]}")
    adv = centered / (jnp.std(r_bg, axis=-1, ddof=1, keepdims=True) + eps)
  elif scale == "batch":
    if r_bg.size < 2:
      raise ValueError("scale='batch' needs at least 2 rewards")
    adv = centered / (jnp.std(r_bg, ddof=1) + eps)
  elif scale == "none":
    adv = centered
  else:
    raise ValueError(f"unknown advantage scale {scale!r}; expected 'group', 'batch' or 'none'")
  return adv.reshape(rewards.shape)


def kl_k3(logp: Array, logp_ref: Array) -> Array:
  """k3 estimate of KL[pi || pi_ref] per sampled token: exp(ref - logp) - (ref - logp) - 1 >= 0."""
  d = logp_ref - logp
  return jnp.exp(d) - d - 1.0


def _masked_mean(x: Array, mask: Array) -> Array:
  return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def grpo_token_loss(logp_new_bt: Array, logp_old_bt: Array | None, logp_ref_bt: Array | None, adv_b: Array,
                    mask_bt: Array, *, eps_low: float = 0.2, eps_high: float | None = None, beta: float = 0.04,
                    aggregation: Aggregation = "grpo", max_completion_length: int | None = None
                    ) -> tuple[Array, dict[str, Array]]:
  """Clipped-surrogate GRPO loss (to minimise) and metrics.

  logp_*_bt: (B, T) log-probs of the sampled completion tokens under the current, rollout (old) and reference
  policies; logp_old None means mu = 1 (stop_gradient(logp_new)); logp_ref may be None when beta == 0.
  adv_b: (B,) advantage per completion; mask_bt: (B, T) completion tokens (values elsewhere are ignored, even
  inf/nan). eps_high defaults to eps_low (DAPO's clip-higher when larger). max_completion_length: Dr. GRPO's
  constant normaliser, default T.
  Metrics: kl (token mean; 0 without logp_ref), clip_low / clip_high / clip_region (fraction of tokens whose
  clipped branch is active), ratio_mean / ratio_min / ratio_max, pg_loss (the loss without the KL term).
  """
  if aggregation not in ("grpo", "dapo", "dr_grpo"):
    raise ValueError(f"unknown aggregation {aggregation!r}; expected 'grpo', 'dapo' or 'dr_grpo'")
  if beta != 0.0 and logp_ref_bt is None:
    raise ValueError("beta != 0 needs logp_ref_bt")
  eps_high = eps_low if eps_high is None else eps_high
  mask = mask_bt.astype(logp_new_bt.dtype)
  valid = mask_bt.astype(bool)
  logp_new = jnp.where(valid, logp_new_bt, 0.0)  # padding may hold -inf: keep it out of exp and gradients
  logp_old = jax.lax.stop_gradient(logp_new) if logp_old_bt is None else jnp.where(valid, logp_old_bt, 0.0)
  adv = adv_b.astype(logp_new.dtype)[:, None]

  ratio = jnp.exp(logp_new - logp_old)
  clipped = jnp.clip(ratio, 1.0 - eps_low, 1.0 + eps_high)
  pg_bt = -jnp.minimum(ratio * adv, clipped * adv)
  # The KL is logged whenever the reference log-probs are given, and enters the loss only with beta != 0.
  kl_bt = jnp.zeros_like(pg_bt) if logp_ref_bt is None else kl_k3(logp_new, jnp.where(valid, logp_ref_bt, 0.0))
  loss_bt = pg_bt + beta * kl_bt if beta != 0.0 else pg_bt

  def aggregate(x_bt: Array) -> Array:
    if aggregation == "grpo":
      return jnp.mean(jnp.sum(x_bt * mask, -1) / jnp.maximum(jnp.sum(mask, -1), 1.0))
    if aggregation == "dapo":
      return _masked_mean(x_bt, mask)
    length = x_bt.shape[1] if max_completion_length is None else max_completion_length
    return jnp.sum(x_bt * mask) / (x_bt.shape[0] * length)

  low = (ratio < 1.0 - eps_low) & (adv < 0)
  high = (ratio > 1.0 + eps_high) & (adv > 0)
  ratio_sg = jax.lax.stop_gradient(ratio)
  metrics = {
      "kl": _masked_mean(jax.lax.stop_gradient(kl_bt), mask),
      "clip_low": _masked_mean(low.astype(mask.dtype), mask),
      "clip_high": _masked_mean(high.astype(mask.dtype), mask),
      "clip_region": _masked_mean((low | high).astype(mask.dtype), mask),
      "ratio_mean": _masked_mean(ratio_sg, mask),
      "ratio_min": jnp.min(jnp.where(valid, ratio_sg, jnp.inf)),
      "ratio_max": jnp.max(jnp.where(valid, ratio_sg, -jnp.inf)),
      "pg_loss": jax.lax.stop_gradient(aggregate(pg_bt)),
  }
  return aggregate(loss_bt), metrics
