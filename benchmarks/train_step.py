"""Training throughput at real Qwen2-VL shapes: SFT samples/s and GRPO step time, JAX vs PyTorch on one card.

  python benchmarks/train_step.py --size 2b            # on the GPU machine (random weights, bf16)
  python benchmarks/train_step.py --size tiny --steps 2  # CPU smoke test

JAX: this project's jitted LoRA SFT step (answer-token cross-entropy) and one GRPO step (G rollouts per prompt
with the KV-cache sampler, on-device rewards, adapters-off reference log-probs, one clipped-surrogate update).
PyTorch: transformers' Qwen2VLForConditionalGeneration + peft LoRA (same targets, rank, AdamW) doing the same
work: SFT forward/backward/step; GRPO = `generate` for the group, reference forward with adapters disabled,
policy forward/backward/step. One 400x400 frame per sample (196 visual tokens) and the paper's I_b prompt length.
Prints a markdown table last.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

PROMPT_TEXT_TOKENS = 110   # the I_b prompt + chat template around the image, in Qwen2 tokens
ANSWER_TOKENS = 22         # "[123, 45, 67, 89][1,-1]<|im_end|>\n"
GRID = (1, 28, 28)         # 400x400 -> 392x392 -> 28x28 patches -> 196 merged tokens


def _cfg(size: str, attention: str = "xla"):
  from endovla_jax.model import config as C
  if size == "2b":
    return C.qwen2vl_2b(dtype="bfloat16", param_dtype="bfloat16", attention=attention)
  if size == "7b":
    return C.qwen2vl_7b(dtype="bfloat16", param_dtype="bfloat16", attention=attention)
  return C.tiny(1000, image_token_id=990, video_token_id=991, vision_start_token_id=992, vision_end_token_id=993,
                eos_token_ids=(994, 995), pad_token_id=995)


def _collated(cfg, b: int, with_answer: bool, rng):
  n_img = GRID[1] * GRID[2] // 4
  answer = ANSWER_TOKENS if with_answer else 0
  text = rng.integers(0, min(1000, cfg.vision_start_token_id - 10), (b, PROMPT_TEXT_TOKENS + answer))
  ids = np.concatenate([text[:, :20], np.full((b, 1), cfg.vision_start_token_id),
                        np.full((b, n_img), cfg.image_token_id), np.full((b, 1), cfg.vision_end_token_id),
                        text[:, 20:]], axis=1).astype(np.int32)
  loss = np.zeros_like(ids)
  if answer:
    loss[:, -answer:] = 1
  return {"input_ids": ids, "attention_mask": np.ones_like(ids), "loss_mask": loss,
          "image_grid_thw": np.tile(np.asarray(GRID), (b, 1)).astype(np.int32),
          "pixel_values": rng.standard_normal((b * GRID[1] * GRID[2], 1176)).astype(np.float32)}


def bench_jax(size: str, sft_batch: int, prompts: int, group: int, new_tokens: int, steps: int, rank: int,
              attention: str = "xla"):
  import jax
  import jax.numpy as jnp
  from flax import nnx

  from endovla_jax.model import lora as L
  from endovla_jax.model.batch import model_batch
  from endovla_jax.model.qwen2vl import random_model
  from endovla_jax.model.sampling import SamplingConfig, generate
  from endovla_jax.rl import grpo
  from endovla_jax.train import pipeline, steps as S
  from endovla_jax.train.data import target_positions

  cfg = _cfg(size, attention)
  rng = np.random.default_rng(0)
  model = random_model(cfg)
  L.apply_lora(model, L.LoRAConfig(rank=rank, alpha=2 * rank), nnx.Rngs(1))
  graphdef, tr, rngs, frozen = nnx.split(model, nnx.LoRAParam, nnx.RngState, ...)
  L.set_lora_enabled(model, False)
  graphdef_ref = nnx.split(model, nnx.LoRAParam, nnx.RngState, ...)[0]
  tx, _ = S.make_optimizer(2e-4, "constant", 100)
  opt = tx.init(tr)
  sft_step = S.make_update_step(graphdef, tx, S.sft_loss)
  host = model_batch(_collated(cfg, sft_batch, True, rng), cfg)
  # As the training app's Batcher: logits at the answer positions only.
  host["target_pos_bk"], host["target_mask_bk"] = target_positions(host["loss_mask_bt"], -(-ANSWER_TOKENS // 8) * 8)
  batch = {k: jax.device_put(v) for k, v in host.items() if k in pipeline.DEVICE_KEYS}
  out = {}
  for i in range(steps + 1):
    if i == 1:
      jax.block_until_ready(tr)
      t0 = time.perf_counter()
    tr, opt, rngs, m = sft_step(tr, opt, rngs, frozen, batch)
  jax.block_until_ready(m)
  out["sft_samples_per_s"] = steps * sft_batch / (time.perf_counter() - t0)
  print("jax sft_samples_per_s", out["sft_samples_per_s"], flush=True)  # partial result survives a time limit

  grpo_step = S.make_update_step(graphdef, tx, lambda mm, b: S.grpo_loss(
      mm, b, beta=0.04, eps_low=0.2, eps_high=None, aggregation="grpo", max_completion_length=new_tokens))
  prompt = model_batch(_collated(cfg, prompts, False, rng), cfg)
  prompt = pipeline.repeat_groups(prompt, group)
  sampling = SamplingConfig(max_new_tokens=new_tokens, min_new_tokens=new_tokens, temperature=1.0)

  def one_grpo(key):
    o = generate((graphdef, nnx.State.merge(tr, rngs, frozen)), prompt, key, sampling)
    tokens, mask = np.asarray(o.tokens_bn), np.asarray(o.mask_bn)
    rewards = jnp.asarray(rng.random(tokens.shape[0]), jnp.float32)  # reward cost is negligible; see rl tests
    seq = pipeline.to_device(pipeline.assemble_sequences(prompt, tokens, mask),
                             keys=pipeline.DEVICE_KEYS + ("completion_mask_bt",))
    seq["advantages_b"] = grpo.group_advantages(rewards, group)
    seq["ref_logp_bt"] = S.sequence_logprobs(graphdef_ref, (tr, rngs, frozen), seq)
    return grpo_step(tr, opt, rngs, frozen, seq)

  for i in range(steps + 1):
    if i == 1:
      t0 = time.perf_counter()
    tr, opt, rngs, m = one_grpo(jax.random.key(i))
    jax.block_until_ready(m)
  out["grpo_step_s"] = (time.perf_counter() - t0) / steps
  print("jax grpo_step_s", out["grpo_step_s"], flush=True)  # partial result survives a time limit
  return out


def bench_torch(size: str, sft_batch: int, prompts: int, group: int, new_tokens: int, steps: int, rank: int):
  import torch
  from peft import LoraConfig, get_peft_model
  from transformers import Qwen2VLForConditionalGeneration

  cfg = _cfg(size)
  dev = "cuda" if torch.cuda.is_available() else "cpu"
  dtype = torch.bfloat16 if dev == "cuda" else torch.float32
  hf_cfg = cfg.to_hf()
  hf_cfg._attn_implementation = "sdpa"
  torch.manual_seed(0)
  model = Qwen2VLForConditionalGeneration(hf_cfg).to(dev, dtype)
  model = get_peft_model(model, LoraConfig(r=rank, lora_alpha=2 * rank, target_modules=[
      "q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"],
      exclude_modules=r".*visual.*"))
  opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=2e-4)
  rng = np.random.default_rng(0)

  def tensors(c):
    t = {k: torch.as_tensor(v).to(dev) for k, v in c.items() if k != "loss_mask"}
    t = {k: (v.long() if not v.is_floating_point() else v) for k, v in t.items()}
    t["pixel_values"] = t["pixel_values"].to(dtype)
    t["mm_token_type_ids"] = (t["input_ids"] == cfg.image_token_id).long()
    return t

  c = _collated(cfg, sft_batch, True, rng)
  batch = tensors(c)
  labels = torch.where(torch.as_tensor(c["loss_mask"]).to(dev) > 0, batch["input_ids"], -100)

  def sync():
    if dev == "cuda":
      torch.cuda.synchronize()

  out = {}
  for i in range(steps + 1):
    if i == 1:
      sync()
      t0 = time.perf_counter()
    loss = model(**batch, labels=labels).loss
    loss.backward()
    opt.step()
    opt.zero_grad(set_to_none=True)
  sync()
  out["sft_samples_per_s"] = steps * sft_batch / (time.perf_counter() - t0)
  print("torch sft_samples_per_s", out["sft_samples_per_s"], flush=True)  # partial result survives a time limit

  p = tensors(_collated(cfg, prompts, False, rng))
  rep = {k: (v.repeat_interleave(group, 0) if k != "pixel_values" else v.repeat(group, 1).reshape(-1, v.shape[1]))
         for k, v in p.items()}
  rep["image_grid_thw"] = p["image_grid_thw"].repeat_interleave(group, 0)
  t_prompt = rep["input_ids"].shape[1]
  for i in range(steps + 1):
    if i == 1:
      sync()
      t0 = time.perf_counter()
    with torch.no_grad():
      seqs = model.generate(**rep, max_new_tokens=new_tokens, min_new_tokens=new_tokens, do_sample=True,
                            temperature=1.0, top_k=0,
                            suppress_tokens=[cfg.image_token_id, cfg.video_token_id, cfg.vision_start_token_id,
                                             cfg.vision_end_token_id])
    full = {k: v for k, v in rep.items() if k not in ("input_ids", "attention_mask", "mm_token_type_ids")}
    full["input_ids"] = seqs
    full["attention_mask"] = torch.ones_like(seqs)
    full["mm_token_type_ids"] = (seqs == cfg.image_token_id).long()
    with torch.no_grad(), model.disable_adapter():
      ref = torch.log_softmax(model(**full).logits[:, t_prompt - 1:-1].float(), -1)
    logits = model(**full).logits[:, t_prompt - 1:-1].float()
    logp = torch.log_softmax(logits, -1).gather(-1, seqs[:, t_prompt:, None])[..., 0]
    ref_lp = ref.gather(-1, seqs[:, t_prompt:, None])[..., 0]
    adv = torch.randn(seqs.shape[0], 1, device=dev)
    kl = torch.exp(ref_lp - logp) - (ref_lp - logp) - 1
    loss = (-(torch.exp(logp - logp.detach()) * adv) + 0.04 * kl).mean()
    loss.backward()
    opt.step()
    opt.zero_grad(set_to_none=True)
  sync()
  out["grpo_step_s"] = (time.perf_counter() - t0) / steps
  print("torch grpo_step_s", out["grpo_step_s"], flush=True)  # partial result survives a time limit
  return out


def main():
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--size", default="2b", choices=("tiny", "2b", "7b"))
  ap.add_argument("--sft-batch", type=int, default=2)
  ap.add_argument("--prompts", type=int, default=4)
  ap.add_argument("--group", type=int, default=4)
  ap.add_argument("--new-tokens", type=int, default=20)
  ap.add_argument("--steps", type=int, default=5)
  ap.add_argument("--rank", type=int, default=16)
  ap.add_argument("--skip-torch", action="store_true")
  ap.add_argument("--skip-jax", action="store_true", help="PyTorch only (the two sides fit one device call apart)")
  ap.add_argument("--attention", default="xla", help="JAX side: xla | cudnn (Qwen2VLConfig.attention)")
  args = ap.parse_args()
  common = (args.size, args.sft_batch, args.prompts, args.group, args.new_tokens, args.steps, args.rank)
  import jax
  device = str(jax.devices()[0].device_kind)
  j = None if args.skip_jax else bench_jax(*common, attention=args.attention)
  t = None if args.skip_torch else bench_torch(*common)
  rows = [("SFT samples/s (batch %d)" % args.sft_batch, "sft_samples_per_s", True),
          ("GRPO step s (%d prompts x G=%d, %d tokens)" % (args.prompts, args.group, args.new_tokens),
           "grpo_step_s", False)]
  print(f"\n## Training throughput, Qwen2-VL-{args.size} shape, random weights, bf16, LoRA r={args.rank}, {device}, "
        f"JAX attention {args.attention}\n")
  print("| metric | JAX (endovla_jax) | PyTorch (transformers+peft) | speed-up |")
  print("|---|---|---|---|")
  for name, key, higher in rows:
    jv = "-" if j is None else f"{j[key]:.3f}"
    tv = "-" if t is None else f"{t[key]:.3f}"
    ratio = "-" if j is None or t is None else f"{(j[key] / t[key]) if higher else (t[key] / j[key]):.2f}x"
    print(f"| {name} | {jv} | {tv} | {ratio} |")


if __name__ == "__main__":
  main()
