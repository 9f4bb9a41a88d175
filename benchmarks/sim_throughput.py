"""Simulator throughput: env steps/s with rendering (400x400, 224x224) and physics-only steps/s, batched.

Timed: one jitted batched env step (eq. 1 motor update, MJX physics of `substeps` substeps, render with GT boxes,
labels) with random actions, median of `--repeats` calls after a warm-up; the jit (trace + compile) time of each
function is reported apart. Physics-only: the same MJX physics step without rendering. A markdown table last.

  python benchmarks/sim_throughput.py                       # GPU: batches 1024, 4096; 400 and 224 px
  python benchmarks/sim_throughput.py --cpu                 # CPU: batches 16, 64; 400, 224 and 64 px
  python benchmarks/sim_throughput.py --batches 256 --sizes 64 --chunk 128
  python benchmarks/sim_throughput.py --batches 1024 --sizes 400 --hlo --hlo-dir /tmp/hlo   # how fused it is
  python benchmarks/sim_throughput.py --batches 1024 --sizes 400 --shaders xla pallas --pallas-blocks 128 256
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
# MJX on CPU compiles pathologically slowly with XLA's fusion emitters (endovla_jax.xla_flags).
from endovla_jax.xla_flags import set_mjx_cpu_flags  # noqa: E402

set_mjx_cpu_flags()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from mujoco import mjx  # noqa: E402

from endovla_jax.sim import env as E  # noqa: E402
from endovla_jax.sim import robot as rb  # noqa: E402


def _time(fn, args, repeats: int) -> tuple[float, float]:
  """(jit seconds of the first call, median seconds of the next `repeats` calls)."""
  t0 = time.perf_counter()
  jax.block_until_ready(fn(*args))
  jit_s = time.perf_counter() - t0
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - t0)
  return jit_s, statistics.median(times)


def hlo_stats(fn, args, per: int, dump: str | None, name: str) -> str:
  """Kernels in the compiled program and XLA's cost estimate per env: how fused the renderer is. A per-pixel
  shader that XLA keeps in one fusion reads and writes a few bytes per pixel; one it splits materialises its
  intermediates in HBM (bytes per pixel in the hundreds)."""
  compiled = fn.lower(*args).compile()
  text = compiled.as_text()
  if dump:
    os.makedirs(dump, exist_ok=True)
    with open(os.path.join(dump, f"{name}.hlo.txt"), "w") as f:
      f.write(text)
  lines = text.splitlines()
  fusions = sum(1 for ln in lines if " fusion(" in ln and "calls=" in ln)
  custom = sum(1 for ln in lines if "custom-call(" in ln)
  cost = compiled.cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else (cost or {})
  flops, nbytes = cost.get("flops", float("nan")), cost.get("bytes accessed", float("nan"))
  return (f"{fusions} fusion kernels, {custom} custom calls; XLA cost per env {flops / per / 1e6:.1f} MFLOP, "
          f"{nbytes / per / 1e6:.2f} MB accessed")


def bench_env(task: str, size: int, batch: int, repeats: int, chunk: int | None, hlo: bool = False,
              dump: str | None = None, shader: dict | None = None) -> dict:
  shader = shader or {"shader": "xla"}
  env = E.make_env(task, render={"height": size, "width": size, **shader})
  venv = E.VmapWrapper(env, chunk=chunk)
  states = jax.jit(venv.reset)(jax.random.split(jax.random.key(0), batch))
  actions = jax.random.randint(jax.random.key(1), (batch,), 0, 5)
  step = jax.jit(venv.step)
  jit_s, run_s = _time(step, (states, actions), repeats)
  label = " ".join(f"{v}" for v in shader.values())
  row = {"case": f"env step {task} {size}x{size} {label}", "batch": batch, "jit_s": jit_s, "step_ms": 1e3 * run_s,
         "steps_per_s": batch / run_s}
  if hlo:
    name = f"env_step_{task}_{size}px_b{batch}_{label.replace(' ', '_')}"
    row["hlo"] = hlo_stats(step, (states, actions), batch, dump, name)
  return row


def bench_physics(batch: int, repeats: int) -> dict:
  cfg = rb.RobotConfig()
  _, model = rb.build_model(cfg)
  data = jax.vmap(lambda _: mjx.make_data(model))(jnp.arange(batch))
  ctrl = jax.random.uniform(jax.random.key(0), (batch, 2), minval=-1.0, maxval=1.0)
  fn = jax.jit(jax.vmap(lambda d, c: rb.physics_step(cfg, model, d, c)))
  jit_s, run_s = _time(fn, (data, ctrl), repeats)
  return {"case": f"physics only ({cfg.substeps} substeps)", "batch": batch, "jit_s": jit_s,
          "step_ms": 1e3 * run_s, "steps_per_s": batch / run_s}


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--cpu", action="store_true", help="CPU preset: small batches, adds a 64 px case")
  p.add_argument("--batches", type=int, nargs="+", default=None)
  p.add_argument("--sizes", type=int, nargs="+", default=None)
  p.add_argument("--tasks", nargs="+", default=["pp"])
  p.add_argument("--repeats", type=int, default=5)
  p.add_argument("--chunk", type=int, default=None, help="envs rendered at a time (bounds memory)")
  p.add_argument("--hlo", action="store_true", help="also report kernel count and XLA's cost estimate per env")
  p.add_argument("--hlo-dir", default=None, help="with --hlo: write each compiled program's HLO text here")
  p.add_argument("--shaders", nargs="+", default=["xla"], help="RenderConfig.shader values to compare: xla pallas")
  p.add_argument("--pallas-blocks", type=int, nargs="+", default=[256], help="pixels per Pallas program")
  p.add_argument("--pallas-warps", type=int, nargs="+", default=[4], help="warps per Pallas program (GPU)")
  args = p.parse_args()
  shaders = [{"shader": "xla"}] if "xla" in args.shaders else []
  if "pallas" in args.shaders:
    shaders += [{"shader": "pallas", "pallas_block": bl, "pallas_warps": w}
                for bl in args.pallas_blocks for w in args.pallas_warps]
  batches = args.batches or ([16, 64] if args.cpu else [1024, 4096])
  sizes = args.sizes or ([400, 224, 64] if args.cpu else [400, 224])
  print(f"devices: {jax.devices()}", flush=True)
  rows = []
  for b in batches:
    rows.append(bench_physics(b, args.repeats))
    print(rows[-1], flush=True)
  for task in args.tasks:
    for size in sizes:
      for b in batches:
        for shader in shaders:
          try:
            rows.append(bench_env(task, size, b, args.repeats, args.chunk, args.hlo, args.hlo_dir, shader))
          except Exception as e:  # noqa: BLE001 - e.g. a Triton lowering or resource error: report, go on
            print(f"{task} {size}px b{b} {shader}: FAILED {type(e).__name__}: {str(e)[:400]}", flush=True)
            continue
          print(rows[-1], flush=True)
  print(f"\n| case | batch | jit (s) | step (ms) | env steps/s |  ({jax.devices()[0].device_kind})")
  print("|---|---|---|---|---|")
  for r in rows:
    print(f"| {r['case']} | {r['batch']} | {r['jit_s']:.1f} | {r['step_ms']:.2f} | {r['steps_per_s']:,.0f} |")
  for r in rows:
    if "hlo" in r:
      print(f"{r['case']} @ {r['batch']}: {r['hlo']}")


if __name__ == "__main__":
  main()
