"""Scaling of training over a device mesh: SFT samples/s and GRPO step time on 1 vs N devices.

  python benchmarks/scaling.py --size 2b                 # a machine with N GPUs: 1, then all N (data parallel)
  python benchmarks/scaling.py --size 7b --mesh fsdp     # weights + optimizer state split over the devices
  python benchmarks/scaling.py --tiny                    # CPU smoke test: tiny shapes on 8 fake CPU devices

Weak scaling: every device gets the same rows (`--per-device-batch` SFT samples, `--prompts-per-device` GRPO
prompts x G), so the global batch grows with the device count; efficiency = (throughput on N / N) / throughput
on 1. The steps are the training app's own (`train.steps.make_update_step` with a `ShardingPlan`, the sharded
KV-cache sampler, adapters-off reference log-probs), on random weights at the Qwen2-VL-2B/7B shapes in bf16
(LoRA on every LLM linear), one 400x400 frame per sample (196 visual tokens) and the I_b prompt length
(shapes from benchmarks/train_step.py). Prints a markdown table last.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from train_step import _cfg, _collated  # benchmarks/ is on sys.path when run as a script


def parse_args():
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--size", default="2b", choices=("tiny", "2b", "7b"))
  ap.add_argument("--tiny", action="store_true", help="tiny shapes on 8 fake CPU devices (smoke test)")
  ap.add_argument("--mesh", default="data", choices=("data", "fsdp"), help="which mesh axis the devices form")
  ap.add_argument("--devices", default="", help="comma-separated device counts (default: 1 and all)")
  ap.add_argument("--per-device-batch", type=int, default=2)
  ap.add_argument("--prompts-per-device", type=int, default=1)
  ap.add_argument("--group", type=int, default=4)
  ap.add_argument("--new-tokens", type=int, default=20)
  ap.add_argument("--steps", type=int, default=5)
  ap.add_argument("--rank", type=int, default=16)
  args = ap.parse_args()
  if args.tiny:
    args.size, args.steps, args.new_tokens = "tiny", min(args.steps, 2), min(args.new_tokens, 4)
    # Must precede the first jax import (backend start-up reads it).
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8").strip()
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
  return args


def bench(args, n_devices: int, model) -> dict[str, float]:
  import jax
  import jax.numpy as jnp
  from flax import nnx

  from endovla_jax import sharding
  from endovla_jax.model import lora as L
  from endovla_jax.model.batch import model_batch
  from endovla_jax.model.sampling import Sampler, SamplingConfig
  from endovla_jax.rl import grpo
  from endovla_jax.train import pipeline, steps as S

  axes = {"data": n_devices, "fsdp": 1} if args.mesh == "data" else {"data": 1, "fsdp": n_devices}
  plan = sharding.plan_from_config(sharding.MeshConfig(tensor=1, **axes), devices=jax.devices()[:n_devices])
  cfg, rng = model.cfg, np.random.default_rng(0)
  graphdef, tr, rngs, frozen = nnx.split(model, nnx.LoRAParam, nnx.RngState, ...)
  L.set_lora_enabled(model, False)
  graphdef_ref = nnx.split(model, nnx.LoRAParam, nnx.RngState, ...)[0]
  L.set_lora_enabled(model, True)
  tr, rngs, frozen = plan.put_state((jax.tree.map(jnp.copy, tr), rngs, frozen))
  tx, _ = S.make_optimizer(2e-4, "constant", 100)
  opt = plan.put_state(tx.init(tr))
  out = {}

  b = args.per_device_batch * n_devices
  sft_step = S.make_update_step(graphdef, tx, S.sft_loss, plan)
  batch = pipeline.to_device(model_batch(_collated(cfg, b, True, rng), cfg), plan=plan)
  for i in range(args.steps + 1):
    if i == 1:
      jax.block_until_ready(tr)
      t0 = time.perf_counter()
    tr, opt, rngs, m = sft_step(tr, opt, rngs, frozen, batch)
  jax.block_until_ready(m)
  out["sft_samples_per_s"] = args.steps * b / (time.perf_counter() - t0)

  grpo_step = S.make_update_step(graphdef, tx, lambda mm, bb: S.grpo_loss(
      mm, bb, beta=0.04, eps_low=0.2, eps_high=None, aggregation="grpo", max_completion_length=args.new_tokens),
      plan)
  prompts = args.prompts_per_device * n_devices
  prompt = pipeline.repeat_groups(model_batch(_collated(cfg, prompts, False, rng), cfg), args.group)
  sampling = SamplingConfig(max_new_tokens=args.new_tokens, min_new_tokens=args.new_tokens, temperature=1.0)
  sampler = Sampler((graphdef, nnx.merge_state(tr, rngs, frozen)), sampling, plan=plan)

  def one_grpo(key, tr, opt, rngs):
    o = sampler(prompt, key, state=nnx.merge_state(tr, rngs, frozen))
    tokens, mask = sharding.to_host((o.tokens_bn, o.mask_bn))
    seq = pipeline.to_device(pipeline.assemble_sequences(prompt, tokens, mask),
                             keys=pipeline.DEVICE_KEYS + ("completion_mask_bt",), plan=plan)
    rewards = jnp.asarray(rng.random(tokens.shape[0]), jnp.float32)  # reward cost is negligible (rl tests)
    seq["advantages_b"] = grpo.group_advantages(rewards, args.group)
    seq["ref_logp_bt"] = S.sequence_logprobs(graphdef_ref, (tr, rngs, frozen), seq, plan=plan)
    return grpo_step(tr, opt, rngs, frozen, seq)

  for i in range(args.steps + 1):
    if i == 1:
      t0 = time.perf_counter()
    tr, opt, rngs, m = one_grpo(jax.random.key(i), tr, opt, rngs)
    jax.block_until_ready(m)
  out["grpo_step_s"] = (time.perf_counter() - t0) / args.steps
  out["grpo_samples_per_s"] = prompts * args.group / out["grpo_step_s"]
  out["sft_batch"], out["grpo_rows"] = b, prompts * args.group
  return out


def main():
  args = parse_args()
  import jax
  from flax import nnx

  from endovla_jax.model import lora as L
  from endovla_jax.model.qwen2vl import Qwen2VL

  n_all = len(jax.devices())
  counts = [int(c) for c in args.devices.split(",")] if args.devices else sorted({1, n_all})
  model = Qwen2VL(_cfg(args.size), rngs=nnx.Rngs(0))
  L.apply_lora(model, L.LoRAConfig(rank=args.rank, alpha=2 * args.rank), nnx.Rngs(1))
  results = {}
  for n in counts:
    results[n] = bench(args, n, model)
    print(f"{n} device(s): {results[n]}", flush=True)
  base = results[counts[0]]
  kind = jax.devices()[0].device_kind
  print(f"\n## Scaling, Qwen2-VL-{args.size} shape, random weights, LoRA r={args.rank}, mesh axis {args.mesh}, "
        f"{kind} ({jax.process_count()} process(es))\n")
  print(f"Weak scaling: {args.per_device_batch} SFT samples and {args.prompts_per_device} prompt(s) x "
        f"G={args.group} ({args.new_tokens} new tokens) per device; efficiency vs {counts[0]} device(s).\n")
  print("| devices | SFT batch | SFT samples/s | SFT efficiency | GRPO rows | GRPO step s | GRPO samples/s "
        "| GRPO efficiency |")
  print("|---|---|---|---|---|---|---|---|")
  for n in counts:
    r = results[n]
    scale = n / counts[0]
    sft_eff = r["sft_samples_per_s"] / (scale * base["sft_samples_per_s"])
    grpo_eff = r["grpo_samples_per_s"] / (scale * base["grpo_samples_per_s"])
    print(f"| {n} | {r['sft_batch']} | {r['sft_samples_per_s']:.2f} | {sft_eff:.0%} | {r['grpo_rows']} | "
          f"{r['grpo_step_s']:.3f} | {r['grpo_samples_per_s']:.2f} | {grpo_eff:.0%} |")


if __name__ == "__main__":
  main()
