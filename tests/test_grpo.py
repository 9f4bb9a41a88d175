"""GRPO math vs torch / numpy references and finite differences."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from endovla_jax.rl import grpo

_STATIC = ("eps_low", "eps_high", "beta", "aggregation", "max_completion_length")
_adv = jax.jit(grpo.group_advantages, static_argnames=("group_size", "scale"))
_loss = jax.jit(grpo.grpo_token_loss, static_argnames=_STATIC)


def _torch_advantages(rewards_bg, scale, eps=1e-4):
  """As VLM-R1 / TRL: group mean, torch's (unbiased) std per group or over the batch."""
  r = torch.tensor(np.asarray(rewards_bg, np.float64))
  centered = r - r.mean(-1, keepdim=True)
  if scale == "none":
    return centered.numpy()
  std = r.std(-1, keepdim=True) if scale == "group" else r.std()
  return (centered / (std + eps)).numpy()


@pytest.mark.parametrize("scale", ["group", "batch", "none"])
def test_group_advantages_vs_torch(scale):
  rng = np.random.default_rng(0)
  r_bg = rng.uniform(0, 3, (5, 4)).astype(np.float32)
  r_bg[2] = 1.5  # zero-variance group: advantages 0, not nan
  want = _torch_advantages(r_bg, scale)
  np.testing.assert_allclose(_adv(r_bg, scale=scale), want, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(_adv(r_bg.reshape(-1), 4, scale=scale), want.reshape(-1), rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(_adv(r_bg, scale=scale)[2], 0.0)


def test_group_advantages_errors():
  with pytest.raises(ValueError, match="group_size"):
    grpo.group_advantages(jnp.zeros(10), 4)
  with pytest.raises(ValueError, match="group size >= 2"):
    grpo.group_advantages(jnp.zeros((3, 1)))
  with pytest.raises(ValueError, match="unknown advantage scale"):
    grpo.group_advantages(jnp.zeros((3, 2)), scale="std")
  with pytest.raises(ValueError, match="unknown aggregation"):
    grpo.grpo_token_loss(jnp.zeros((1, 2)), None, jnp.zeros((1, 2)), jnp.zeros(1), jnp.ones((1, 2)),
                         aggregation="mean")


def test_kl_k3():
  rng = np.random.default_rng(1)
  a, b = rng.normal(0, 2, (2, 1000)).astype(np.float32)
  k = np.asarray(grpo.kl_k3(a, b))
  assert (k >= 0).all()
  np.testing.assert_array_equal(grpo.kl_k3(a, a), 0.0)
  # Unbiased: E_{x~p}[k3(log p(x), log q(x))] = KL(p || q), exactly for a categorical expectation.
  logits_p, logits_q = rng.normal(0, 1, (2, 7))
  logp = logits_p - np.logaddexp.reduce(logits_p)
  logq = logits_q - np.logaddexp.reduce(logits_q)
  with jax.enable_x64(True):
    expected_k3 = float(np.sum(np.exp(logp) * np.asarray(grpo.kl_k3(jnp.asarray(logp), jnp.asarray(logq)))))
  np.testing.assert_allclose(expected_k3, np.sum(np.exp(logp) * (logp - logq)), rtol=1e-10)


def _np_loss(new, old, ref, adv, mask, eps_low, eps_high, beta, aggregation, max_len):
  """Plain numpy (float64) GRPO loss and metrics, written from the VLM-R1/TRL formulas."""
  new, old, ref, adv, mask = (np.asarray(x, np.float64) for x in (new, old, ref, adv, mask))
  ratio = np.exp(new - old)
  a = adv[:, None]
  per_tok = -np.minimum(ratio * a, np.clip(ratio, 1 - eps_low, 1 + eps_high) * a)
  kl = np.exp(ref - new) - (ref - new) - 1
  per_tok = per_tok + beta * kl
  if aggregation == "grpo":
    loss = np.mean([(per_tok[b] * mask[b]).sum() / max(mask[b].sum(), 1) for b in range(len(mask))])
  elif aggregation == "dapo":
    loss = (per_tok * mask).sum() / mask.sum()
  else:
    loss = (per_tok * mask).sum() / (len(mask) * max_len)
  m = mask > 0
  low = (ratio < 1 - eps_low) & (a < 0)
  high = (ratio > 1 + eps_high) & (a > 0)
  metrics = {"kl": kl[m].mean(), "clip_low": low[m].mean(), "clip_high": high[m].mean(),
             "clip_region": (low | high)[m].mean(), "ratio_mean": ratio[m].mean(), "ratio_min": ratio[m].min(),
             "ratio_max": ratio[m].max()}
  return loss, metrics


def _problem(seed, b=4, t=6):
  rng = np.random.default_rng(seed)
  new = rng.normal(-2, 0.5, (b, t)).astype(np.float32)
  old = (new + rng.normal(0, 0.3, (b, t))).astype(np.float32)
  ref = (new + rng.normal(0, 0.3, (b, t))).astype(np.float32)
  adv = rng.normal(0, 1, b).astype(np.float32)
  mask = np.ones((b, t), bool)
  mask[1, 3:] = False  # rows of different lengths
  mask[2, 1:] = False
  new[~mask] = -np.inf  # padding garbage must not leak into loss or metrics
  old[~mask] = np.nan
  return new, old, ref, adv, mask


@pytest.mark.parametrize("aggregation,eps_high,beta,max_len", [
    ("grpo", None, 0.04, None), ("grpo", 0.28, 0.04, None), ("grpo", None, 0.0, None),
    ("dapo", None, 0.04, None), ("dapo", 0.28, 0.1, None),
    ("dr_grpo", None, 0.04, None), ("dr_grpo", 0.28, 0.04, 10)])
def test_loss_vs_numpy(aggregation, eps_high, beta, max_len):
  new, old, ref, adv, mask = _problem(2)
  loss, metrics = _loss(new, old, ref, adv, mask, eps_low=0.2, eps_high=eps_high, beta=beta,
                        aggregation=aggregation, max_completion_length=max_len)
  want, want_metrics = _np_loss(np.where(mask, new, 0), np.where(mask, old, 0), ref, adv, mask, 0.2,
                                0.2 if eps_high is None else eps_high, beta, aggregation,
                                max_len or mask.shape[1])
  np.testing.assert_allclose(loss, want, rtol=1e-5, atol=1e-6)
  for k, v in want_metrics.items():
    np.testing.assert_allclose(metrics[k], v, rtol=1e-5, atol=1e-6, err_msg=k)
  assert 0 < want_metrics["clip_region"] < 1  # the problem exercises both clipped and unclipped tokens


def test_gradient_vs_finite_differences():
  """d loss / d logits of a tiny softmax policy, float64, every aggregation, ratios away from the clip kinks."""
  with jax.enable_x64(True):
    rng = np.random.default_rng(3)
    b, t, v = 3, 4, 5
    logits = jnp.asarray(rng.normal(0, 1, (b, t, v)))
    tokens = jnp.asarray(rng.integers(0, v, (b, t)))
    mask = jnp.asarray(np.array([[1, 1, 1, 1], [1, 1, 0, 0], [1, 1, 1, 0]], bool))
    adv = jnp.asarray([1.0, -0.7, 0.4])

    def logp_of(lg):
      return jnp.take_along_axis(jax.nn.log_softmax(lg, -1), tokens[..., None], -1)[..., 0]

    logp0 = logp_of(logits)
    # ratios e^{+-0.05} (inside the clip range) or e^{+-0.6} (outside): far from the non-differentiable 1 +- eps
    shift = jnp.asarray(rng.choice([-0.6, -0.05, 0.05, 0.6], (b, t)))
    old = logp0 - shift
    ref = logp0 + jnp.asarray(rng.normal(0, 0.2, (b, t)))
    for aggregation in ("grpo", "dapo", "dr_grpo"):
      f = jax.jit(functools.partial(lambda lg, agg: grpo.grpo_token_loss(
          logp_of(lg), old, ref, adv, mask, eps_high=0.3, aggregation=agg)[0], agg=aggregation))
      g = np.asarray(jax.grad(f)(logits))
      h = 1e-6
      fd = np.zeros_like(g)
      for idx in np.ndindex(*logits.shape):
        e = np.zeros(logits.shape)
        e[idx] = h
        fd[idx] = (float(f(logits + e)) - float(f(logits - e))) / (2 * h)
      np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-9, err_msg=aggregation)
      assert np.abs(g).max() > 1e-3


def test_mu1_ratio_is_one_gradient_is_policy_gradient():
  """logp_old = None: ratio 1, nothing clipped, and d loss / d logp = (-A + beta (1 - e^{ref - logp})) / (B |o|)."""
  new, _, ref, adv, mask = _problem(4)
  beta = 0.04
  loss, metrics = _loss(new, None, ref, adv, mask, beta=beta)
  assert float(metrics["ratio_mean"]) == 1.0 and float(metrics["ratio_min"]) == float(metrics["ratio_max"]) == 1.0
  assert float(metrics["clip_region"]) == 0.0
  grad = np.asarray(jax.grad(lambda x: grpo.grpo_token_loss(x, None, ref, adv, mask, beta=beta)[0])(new))
  newm = np.where(mask, new, 0.0).astype(np.float64)
  want = (-adv[:, None] + beta * (1 - np.exp(ref - newm))) * mask / mask.sum(1, keepdims=True) / len(mask)
  np.testing.assert_allclose(grad, want, rtol=1e-5, atol=1e-7)
  assert np.isfinite(grad).all() and np.isfinite(float(loss))


def test_clip_fraction_hand_case():
  # row 0, A < 0: ratio 0.5 is below 1 - 0.2 -> the clipped branch is active (low); ratio 1.0 is not.
  # row 1, A > 0: ratio 1.5 is above 1 + eps_high -> high-clipped; ratio 0.5 with A > 0 keeps the unclipped branch.
  ratios = np.array([[0.5, 1.0], [1.5, 0.5]])
  old = np.full((2, 2), -1.0, np.float32)
  new = (old + np.log(ratios)).astype(np.float32)
  adv = np.array([-1.0, 1.0], np.float32)
  mask = np.ones((2, 2), bool)
  _, m = _loss(new, old, new, adv, mask, beta=0.0)
  np.testing.assert_allclose([m["clip_low"], m["clip_high"], m["clip_region"]], [0.25, 0.25, 0.5], atol=1e-6)
  np.testing.assert_allclose([m["ratio_min"], m["ratio_max"], m["ratio_mean"]], [0.5, 1.5, 0.875], atol=1e-6)
  _, m = _loss(new, old, new, adv, mask, beta=0.0, eps_high=0.6)  # 1.5 < 1.6: no longer clipped
  np.testing.assert_allclose([m["clip_low"], m["clip_high"]], [0.25, 0.0], atol=1e-6)
  # Loss by hand (grpo = mean over rows of the token mean): row 0: -(-1 * max(0.5, 0.8)), -(-1 * 1.0) -> 0.8, 1.0;
  # row 1 with eps_high 0.2: -(min(1.5, 1.2)), -(0.5) -> -1.2, -0.5.
  loss, _ = _loss(new, old, new, adv, mask, beta=0.0)
  np.testing.assert_allclose(loss, ((0.8 + 1.0) / 2 + (-1.2 - 0.5) / 2) / 2, atol=1e-6)
