"""What the prefill costs jax before XLA compiles it: trace and lower time, module size and Mosaic GPU kernels.

Traces the 2B's (or 7B's) vision tower + decoder prefill at the sampler's shapes (400x400 frames, I_b prompt) and
lowers it for CUDA, with each `--prefill-kernels` form. No GPU needed: the weights are abstract and the Hopper check
is assumed true, so this CPU sees the module a Hopper GPU would compile. Session 45 found the first call's extra
cost of "mosaic" here: every layer's kernel traced and lowered again (60 for the 2B), now one per shape.

  python benchmarks/prefill_lowering.py                      # 2B, batch 64, xla and mosaic
  python benchmarks/prefill_lowering.py --size 7b --batch 16
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
from flax import nnx

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import latency  # noqa: E402  (the sampler's prompt and batch)

from endovla_jax.model import config as model_config  # noqa: E402
from endovla_jax.model import prefill_kernels, sampling  # noqa: E402
from endovla_jax.model import processor as proc  # noqa: E402
from endovla_jax.model.qwen2vl import Qwen2VL  # noqa: E402


def lowering_cost(cfg: model_config.Qwen2VLConfig, batch: int) -> dict[str, float]:
  """Trace and lower seconds, module bytes and Mosaic GPU custom calls of the prefill at `batch` frames."""
  graphdef, abstract = nnx.split(nnx.eval_shape(lambda: Qwen2VL(cfg, rngs=nnx.Rngs(0))))
  grid = proc.image_grid_thw(latency.FRAME, latency.FRAME, proc.ImageProcessorConfig())
  ids_t, _ = latency.prompt_ids(cfg, None, grid)
  batch_np = latency.build_batch(cfg, ids_t, grid, batch)
  inputs = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in batch_np.items()}
  n_images, unpadded = sampling.uniform_image_count(batch_np), sampling.is_unpadded(batch_np)

  def prefill(state, b):
    m = nnx.merge(graphdef, state)
    return latency.decoder_prefill(m, b, sampling.encode_images(m, b, n_images), unpadded)

  t0 = time.perf_counter()
  traced = jax.jit(prefill).trace(abstract, inputs)
  t1 = time.perf_counter()
  text = traced.lower(lowering_platforms=("cuda",)).as_text()
  t2 = time.perf_counter()
  return {"trace_s": t1 - t0, "lower_s": t2 - t1, "module_mb": len(text) / 1e6,
          "kernels": text.count("custom_call @mosaic_gpu")}


def main(argv: list[str] | None = None) -> None:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--size", default="2b", choices=("2b", "7b"))
  ap.add_argument("--batch", type=int, default=64)
  ap.add_argument("--prefill-kernels", default="xla,mosaic", help="comma list of Qwen2VLConfig.prefill_kernels")
  args = ap.parse_args(argv)
  prefill_kernels.on_hopper = lambda: True  # lowering for a Hopper GPU from any machine
  preset = {"2b": model_config.qwen2vl_2b, "7b": model_config.qwen2vl_7b}[args.size]
  rows = []
  for kernels in args.prefill_kernels.split(","):
    cost = lowering_cost(preset(dtype="bfloat16", param_dtype="bfloat16", prefill_kernels=kernels), args.batch)
    rows.append((kernels, cost))
    print(f"{kernels}: {cost}", flush=True)
  print(f"\n{args.size}, batch {args.batch}, jax {jax.__version__} on {jax.devices()[0].platform}\n")
  print("| prefill kernels | trace s | lower s | module MB | Mosaic GPU custom calls |")
  print("|---|---:|---:|---:|---:|")
  for kernels, c in rows:
    print(f"| {kernels} | {c['trace_s']:.1f} | {c['lower_s']:.1f} | {c['module_mb']:.1f} | {c['kernels']} |")


if __name__ == "__main__":
  main()
