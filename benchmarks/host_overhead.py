"""Host time of one sampler call before the device runs: batch placement, jit dispatch of the weight leaves.

Session 7's profile of the 2B batch-1 call (H200) put ~3 ms of host work before the prefill's first kernel: 1.8 ms
in `Sampler.__call__` (batch checks, host-to-device copies), 1.3 ms of jit dispatch (~730 weight arrays), 0.9 ms
of executable setup. This times those pieces apart on a model with the 2B's leaf structure (ViT depth 32, 28
decoder layers: the same number of weight arrays) at tiny widths, so the device work is short and the host side
shows, with latency.py's frame (784 patches) and prompt layout:

  python benchmarks/host_overhead.py            # any backend; prints a markdown table last
  python benchmarks/host_overhead.py --real-2b  # the real 2B shapes (bf16 weights; GPU)

Rows: placing the batch (`sampling._device_arrays`) with latency.py's mix of device and numpy arrays (also with
the Sampler's `DeviceCopies` holding the small ones' copies already), with all numpy, with all on the device; a
trivial jitted function of the weight leaves alone (dispatch cost of N arguments); the sampler's jitted call
given placed arrays, given numpy straight (jit transfers them itself); the whole `Sampler.__call__` until it
returns (the device runs on), and until its result is ready; the same with `pack_weights="vectors"` / `"all"`
(1-D / all weights stacked by shape, sliced apart inside the jit), and the default sampler (`"vectors"`, the
vision tower as a call of its own ahead of the decoder's).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import sys

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import latency  # noqa: E402
from endovla_jax.model import config as model_config  # noqa: E402
from endovla_jax.model import sampling  # noqa: E402
from endovla_jax.model.qwen2vl import random_model  # noqa: E402


def median_ms(fn, repeats: int) -> float:
  return latency._median_time(fn, repeats) * 1e3


def two_b_structure(real: bool) -> model_config.Qwen2VLConfig:
  if real:
    return model_config.qwen2vl_2b(dtype="bfloat16", param_dtype="bfloat16")
  tiny = latency._tiny_config(num_layers=28, dtype="bfloat16", param_dtype="bfloat16")
  return tiny.replace(vision=dataclasses.replace(tiny.vision, depth=32))


def main(argv: list[str] | None = None) -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--real-2b", action="store_true", help="the real 2B widths (else tiny widths, same leaves)")
  ap.add_argument("--repeats", type=int, default=50)
  ap.add_argument("--new-tokens", type=int, default=2)
  args = ap.parse_args(argv)

  cfg = two_b_structure(args.real_2b)
  grid = (1, 28, 28)  # latency.py's 400x400 frame after smart_resize
  ids_t, _ = latency.prompt_ids(cfg, None, grid)
  batch_np = latency.build_batch(cfg, ids_t, grid, 1)
  mixed = latency.device_batch(batch_np)
  on_device = {k: jax.device_put(v) for k, v in batch_np.items() if k != "image_grid_thw"}
  on_device["image_grid_thw"] = batch_np["image_grid_thw"]  # host metadata, as the processor gives it
  model = random_model(cfg, seed=0)
  config = latency.exact_tokens_config(args.new_tokens, 0)
  samplers = {how: sampling.Sampler(model, config, pack_weights=how, vision_call="joint")  # one call, all weights
              for how in sampling.PACK_WEIGHTS if how != "auto"}
  sampler = samplers["none"]
  key = jax.random.key(0)
  n_images = sampling.uniform_image_count(batch_np)
  leaves = sampler._bound[1]
  print(f"{jax.devices()[0].device_kind}: {len(leaves)} weight arrays, {batch_np['pixel_values_np'].shape[0]} "
        f"patches, prompt {ids_t.shape[0]} tokens, {args.new_tokens} new tokens")

  want = jax.device_get(sampler(mixed, key))  # also compiles
  for how, other in samplers.items():
    if other is sampler:
      continue
    # Packing changes how XLA fuses the weight reads, so bf16 log-probs may differ in their last bits on a GPU.
    got = jax.device_get(other(mixed, key))
    print(f"pack_weights={how!r} ({len(other._bound[1])} arrays): same tokens "
          f"{bool((want.tokens_bn == got.tokens_bn).all())}, max |log-prob diff| "
          f"{float(abs(want.logprobs_bn - got.logprobs_bn).max()):.3g}", flush=True)
  trivial = jax.jit(lambda ls: ls[0].ravel()[0])
  jax.block_until_ready(trivial(leaves))
  placed = sampling._device_arrays(mixed)
  copies = sampling.DeviceCopies()
  sampling._device_arrays(mixed, copies=copies)  # placed once: the timed calls find the copies
  numpy_args = {k: batch_np[k] for k in placed}

  def returns_ms(fn) -> float:
    """Median host ms until `fn()` returns; its results stay referenced (no call waits on a freed buffer) and
    are waited for afterwards, so the next row starts on an idle device."""
    pending = []
    ms = median_ms(lambda: pending.append(fn()), args.repeats)
    jax.block_until_ready(pending)
    return ms

  unpadded = sampling.is_unpadded(batch_np)
  call = lambda arrays: lambda: sampler._fn(leaves, arrays, key, None, n_images, unpadded)  # noqa: E731
  rows = [
      ("place batch: latency.py mix (device pixels/ids/positions)", median_ms(lambda: sampling._device_arrays(mixed),
                                                                              args.repeats)),
      ("place batch: latency.py mix, its small host arrays' copies found again (the Sampler's DeviceCopies)",
       median_ms(lambda: sampling._device_arrays(mixed, copies=copies), args.repeats)),
      ("place batch: all numpy", median_ms(lambda: sampling._device_arrays(batch_np), args.repeats)),
      ("place batch: all on device", median_ms(lambda: sampling._device_arrays(on_device), args.repeats)),
      (f"jit dispatch, trivial fn of {len(leaves)} arrays", returns_ms(lambda: trivial(leaves))),
      ("sampler jit call until it returns: placed arrays", returns_ms(call(placed))),
      ("sampler jit call until it returns: numpy straight to jit", returns_ms(call(numpy_args))),
  ]
  for how, other in samplers.items():  # latency.py's batch mix; the weights as 729 arrays or packed
    run = functools.partial(other, mixed, key)
    rows += [(f"Sampler(pack_weights={how!r}).__call__ until it returns ({len(other._bound[1])} arrays)",
              returns_ms(run)),
             (f"Sampler(pack_weights={how!r}).__call__ until the result is ready",
              median_ms(lambda: jax.block_until_ready(run()), args.repeats))]

  ahead = sampling.Sampler(model, config)  # the default: "vectors" packing, the vision tower as a call ahead
  run = functools.partial(ahead, mixed, key)
  jax.block_until_ready(run())
  rows += [("Sampler() (vision_call='ahead').__call__ until it returns", returns_ms(run)),
           ("Sampler() (vision_call='ahead').__call__ until the result is ready",
            median_ms(lambda: jax.block_until_ready(run()), args.repeats))]

  print("\n| host step | median ms |\n|---|---:|")
  for name, ms in rows:
    print(f"| {name} | {ms:.3f} |")


if __name__ == "__main__":
  main()
