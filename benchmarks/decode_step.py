"""One batch-1 decode step: XLA's ops vs the fused Pallas kernels (`endovla_jax/model/decode_kernels.py`).

At the real Qwen2-VL-2B / -7B shapes (random bf16 weights), from one prefilled cache (a 327-token text prompt):
  1. agreement: one step under each `Qwen2VLConfig.decode_kernels` (`--variants`), relative error of the logits
     and of the new cache row against XLA's (both bf16, so ~1e-2 is rounding);
  2. step time: 16 greedy decode steps in one jitted loop, per variant -> ms per step and the floor
     (decoder + LM-head weight bytes / HBM bandwidth);
  3. where a step goes (`--step-trace`): device time per decode step of each kernel of those loops, weights cold
     in HBM as in the sampler (kernel names without XLA's per-instance suffixes);
  4. kernels: device time of each fused kernel alone at the model's shapes (from a profiler trace), its GB/s and
     share of the HBM peak, with a sweep of launch parameters (columns per program, K splits, warps, pipeline
     stages) for the weight-streaming kernels; the best of each is printed last. Each call reads another copy of
     the weights (together > 2x the L2), so they come from HBM as in a real step; the cache is donated. With
     `--cold` the L2 is flushed before each call, so the activations and the KV cache come from HBM too.

  python benchmarks/decode_step.py --sizes 2b --step-trace   # GPU
  python benchmarks/decode_step.py --tiny --no-sweep     # CPU smoke test (interpreted kernels; times meaningless)
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import re
import statistics
import sys
import time

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402
from jax.experimental import pallas as pl  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import latency as L  # noqa: E402
import profile_sampler as P  # noqa: E402

from endovla_jax.model import decode_kernels as dk  # noqa: E402
from endovla_jax.model.config import DECODE_KERNELS  # noqa: E402
from endovla_jax.model.qwen2vl import graph_def, random_model  # noqa: E402
from endovla_jax.model.text import init_cache  # noqa: E402

PROMPT = 327
STEPS = 16
L2_BYTES = 50 << 20  # H100 / H200


def prefilled(model, cfg, prompt: int):
  """(cache after a random text prompt of `prompt` tokens, its last token) via the XLA path."""
  slots = dk.cache_length(prompt + 2 * STEPS)
  ids = jax.random.randint(jax.random.key(1), (1, prompt), 0, min(cfg.text.vocab_size, 100_000))
  cache = init_cache(cfg.text, 1, slots, dtype=cfg.compute_dtype)

  @jax.jit
  def run(state, ids, cache):
    m = nnx.merge(model[0], state)
    _, cache = m.decode(m.embed(ids), jnp.ones_like(ids), kv_cache=cache, cache_index=0)
    return cache

  return run(model[1], ids, cache), ids[:, -1:]


def steps_fn(graphdef, n: int):
  """n greedy decode steps from slot PROMPT in one jitted loop -> (cache, last token, first step's logits)."""
  @jax.jit
  def run(state, cache, tok):
    m = nnx.merge(graphdef, state)
    ones = jnp.ones((1, 1), jnp.int32)

    def body(i, carry):
      cache, tok, first = carry
      h, cache = m.decode(m.embed(tok), ones, kv_cache=cache, cache_index=PROMPT + i)
      logits = m.logits(h[:, 0]).astype(jnp.float32)
      first = jnp.where(i == 0, logits, first)
      return cache, jnp.argmax(logits, -1).astype(jnp.int32)[:, None], first

    first = jnp.zeros((1, m.cfg.text.vocab_size), jnp.float32)
    return jax.lax.fori_loop(0, n, body, (cache, tok, first))
  return run


def median_seconds(fn, repeats: int = 5) -> float:
  jax.block_until_ready(fn())
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    times.append(time.perf_counter() - t0)
  return statistics.median(times)


def step_seconds(one, many, *args) -> float:
  """Seconds per decode step: (STEPS steps in one loop - 1 step) / (STEPS - 1), medians of 5 calls each."""
  return (median_seconds(lambda: many(*args)) - median_seconds(lambda: one(*args))) / (STEPS - 1)


def rel(a, b) -> float:
  a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
  return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def kernel_cases(cfg, sweep: bool):
  """(kernel, config label, bytes streamed, thunk) for every kernel configuration to trace."""
  t = cfg.text
  d, n, m, hd, inter = t.hidden_size, t.num_heads, t.num_kv_heads, t.head_dim, t.intermediate_size
  dtype = cfg.compute_dtype
  keys = (jax.random.fold_in(jax.random.key(2), i) for i in itertools.count())
  rnd = lambda *shape: (0.02 * jax.random.normal(next(keys), shape, jnp.float32)).astype(dtype)  # noqa: E731
  x_d, act_i = rnd(d), rnd(inter)
  # Copies of each weight set, cycled through call by call: together over twice the L2 (50 MB on an H100), so every
  # call streams from HBM (the same weights every call stay in L2 and read at up to 1.3x the HBM peak).
  copies = lambda nbytes: max(1, -(-2 * L2_BYTES // nbytes))  # noqa: E731
  cycled = lambda *shapes: itertools.cycle([tuple(rnd(*sh) for sh in shapes)  # noqa: E731
                                            for _ in range(copies(sum(math.prod(sh) for sh in shapes) * 2))])
  qkv_w, o_w = cycled((d, n * hd), (d, m * hd), (d, m * hd)), cycled((n * hd, d))
  gate_up_w, down_w = cycled((d, inter), (d, inter)), cycled((inter, d))
  bn_list, target_list = ((32, 64, 128), (128, 256, 512)) if sweep else ((64,), (dk.TARGET_PROGRAMS,))
  launch = [(4, 1), (4, 3), (8, 3), (2, 3), (4, 5)] if sweep else [(4, 3)]
  cases, seen = [], set()

  def add(kernel, label, nbytes, thunk):
    if (kernel, label) not in seen:  # several targets can give one plan
      seen.add((kernel, label))
      cases.append((kernel, label, nbytes, thunk))

  mlp_out, ones_d = jax.random.normal(next(keys), (1, d), jnp.float32), jnp.ones((d,), dtype)
  gemvs = (("qkv", x_d, (n * hd, m * hd, m * hd), qkv_w), ("down", act_i, (d,), down_w))
  for (name, x, cols, weights), bn, target, (warps, stages) in itertools.product(gemvs, bn_list, target_list, launch):
    plan = dk.gemv_plan(x.shape[0], sum(cols), bn=min(bn, min(cols)), target=target)
    fn = jax.jit(lambda x, ws, plan=plan, w_=warps, s_=stages: dk.gemv_partials(x, ws, plan, warps=w_, stages=s_))
    label = f"bn {plan.bn} splits {plan.splits} bk {plan.bk} warps {warps} stages {stages}"
    add(f"gemv {name}", label, x.shape[0] * sum(cols) * 2, lambda fn=fn, x=x, ws=weights: fn(x, next(ws)))
    if name == "qkv":  # the same plan with the input norm folded in, an MLP output as its one partial
      fn = jax.jit(lambda x, p, ws, plan=plan, w_=warps, s_=stages: dk.rmsnorm_gemv_partials(
          x, p, ones_d, 1e-6, ws, plan, warps=w_, stages=s_))
      add("norm+gemv qkv", label, x.shape[0] * sum(cols) * 2, lambda fn=fn, ws=weights: fn(x_d, mlp_out, next(ws)))
  for bn, (warps, stages) in itertools.product(bn_list if sweep else (64,), launch if sweep else [(8, 3)]):
    fn = jax.jit(lambda x, wg, wu, b=bn, w_=warps, s_=stages: dk.swiglu(x, wg, wu, bn=b, warps=w_, stages=s_))
    add("swiglu", f"bn {bn} warps {warps} stages {stages}", 2 * d * inter * 2,
        lambda fn=fn: fn(x_d, *next(gate_up_w)))
  slots = dk.cache_length(PROMPT + STEPS)
  chunks = pl.next_power_of_2(slots // dk.ATTEND_CHUNK)
  o = jax.random.normal(next(keys), (m, n // m, chunks, hd), jnp.float32)
  top = jax.random.normal(next(keys), (m, n // m, chunks), jnp.float32)
  total = 1.0 + jax.random.uniform(next(keys), (m, n // m, chunks), jnp.float32)
  for bn, target, (warps, stages) in itertools.product(bn_list, target_list, launch):
    plan = dk.gemv_plan(n * hd, d, bn=bn, split_unit=hd, target=target)
    fn = jax.jit(lambda o, wo, p=plan, w_=warps, s_=stages: dk.o_proj_partials(o, top, total, wo, dtype=dtype,
                                                                              plan=p, warps=w_, stages=s_))
    label = f"bn {plan.bn} splits {plan.splits} warps {warps} stages {stages}"
    add("o_proj", label, n * hd * d * 2, lambda fn=fn: fn(o, *next(o_w)))
  parts = jax.random.normal(next(keys), (8, d), jnp.float32)
  norm = jax.jit(lambda x, p: dk.residual_rmsnorm(x, p, jnp.ones((d,), dtype), 1e-6))
  add("norm", "8 partials", d * 4 * 9, lambda: norm(x_d, parts))
  kc = rnd(t.num_layers, slots, m, hd)
  vc = rnd(t.num_layers, slots, m, hd)
  qkv_parts = jax.random.normal(next(keys), (8, n + 2 * m, hd), jnp.float32)
  bq, bk, bv = rnd(n, hd), rnd(m, hd), rnd(m, hd)
  cos, sin = jnp.ones((hd,), jnp.float32), jnp.zeros((hd,), jnp.float32)
  valid = jnp.ones((slots,), jnp.int32)
  attend = jax.jit(lambda kc, vc: dk.attend_chunks(qkv_parts, bq, bk, bv, cos, sin, valid, jnp.int32(PROMPT), kc, vc,
                                                    layer=3, n_heads=n), donate_argnums=(0, 1))
  caches = [kc, vc]

  def attend_once():  # donated and fed back: updated in place, no copy of the caches around the kernel
    out = attend(*caches)
    caches[:] = out[:2]
    return out
  add("attend", f"{slots} slots", 2 * slots * m * hd * 2, attend_once)
  return cases


def step_kernel_table(run, calls: int, out_dir: str) -> list[tuple[str, float, int]]:
  """(kernel name without XLA's instance suffix, device us per decode step, instances per step) for `calls` calls
  of `run` (each STEPS decode steps), sorted by time."""
  jax.block_until_ready(run())
  with jax.profiler.trace(out_dir):
    for _ in range(calls):
      jax.block_until_ready(run())
  per = {}
  for k in P.device_kernel_events(P.load_trace(out_dir)):
    name = re.sub(r"(__\d+|[._]\d+)+$", "", k["name"])
    us, count = per.get(name, (0.0, 0))
    per[name] = (us + k["dur"], count + 1)
  steps = calls * STEPS
  return sorted(((name, us / steps, round(count / steps)) for name, (us, count) in per.items()), key=lambda r: -r[1])


def l2_flusher():
  """A thunk that reads and writes 2x the L2 (a donated buffer, +1 each call) and waits for it: run before a kernel
  so that all of its inputs, not only its weights, come cold from HBM as in the step (where the MLP streams ~80
  MB between the attention block's kernels)."""
  buf = [jnp.zeros((2 * L2_BYTES // 4,), jnp.float32)]
  bump = jax.jit(lambda b: b + 1.0, donate_argnums=0)

  def flush():
    buf[0] = jax.block_until_ready(bump(buf[0]))
  return flush


def trace_kernels(cases, bandwidth: float, out_dir: str, calls: int = 20, cold: bool = False):
  """Device time of each case's kernels (profiler trace; `calls` calls each) -> rows (kernel, label, us, GB/s).
  `cold`: the L2 is flushed before every call (outside the timed span)."""
  flush = l2_flusher() if cold else (lambda: None)
  ok = []
  for case in cases:  # compile + warm up outside the trace; a configuration Triton rejects is reported and skipped
    try:
      jax.block_until_ready(case[-1]())
      ok.append(case)
    except Exception as e:  # noqa: BLE001
      print(f"{case[0]} [{case[1]}]: FAILED {type(e).__name__}: {str(e)[:300]}", flush=True)
  cases = ok
  with jax.profiler.trace(out_dir):
    for i, (*_, fn) in enumerate(cases):
      for _ in range(calls):
        flush()
        with jax.profiler.TraceAnnotation(f"case_{i}"):
          jax.block_until_ready(fn())
  events = P.load_trace(out_dir)
  kernels = P.device_kernel_events(events)
  rows = []
  for i, (kernel, label, nbytes, _) in enumerate(cases):
    spans = [(e["ts"], e["ts"] + e["dur"]) for e in events
             if e.get("ph") == "X" and e.get("name") == f"case_{i}"]
    durs = [k["dur"] for k in kernels if any(lo <= k["ts"] < hi for lo, hi in spans)]
    us = statistics.median(durs) if durs else float("nan")
    rows.append((kernel, label, us, nbytes / (us * 1e-6) / 1e9, nbytes / (us * 1e-6) / bandwidth))
  return rows


def main(argv: list[str] | None = None) -> None:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--sizes", default="2b")
  ap.add_argument("--tiny", action="store_true")
  ap.add_argument("--variants", default=",".join(k for k in DECODE_KERNELS if k != "auto"),
                  help=f"comma list of Qwen2VLConfig.decode_kernels ({', '.join(DECODE_KERNELS)}), each optionally "
                       "@N: its split-K GEMVs aim for N programs (decode_kernels.TARGET_PROGRAMS), +norm: the input "
                       "norm as its own kernel (decode_kernels.FOLD_INPUT_NORM off), +rows1 / +rows2 / +rows2in: "
                       "pallas_attention's XLA MLP on one row, on two rows (the second zeros) throughout / into gate "
                       "and up only (decode_kernels.XLA_MLP_ROWS \"one\" / \"two\" / \"two_in\", the default), "
                       "+late: each kernel's independent loads "
                       "in program order, after its reductions (decode_kernels.EARLY_LOADS off), +prefetcho: attend's "
                       "extra programs read o_proj's weight (decode_kernels.PREFETCH_O_PROJ), +block: the attention "
                       "block as one kernel (decode_kernels.FUSE_ATTENTION_BLOCK; +noacq: its waits without the "
                       "acquiring atomic, decode_kernels.WAIT_ACQUIRE off), e.g. "
                       "pallas_attention@96+norm+rows2, pallas_attention+prefetcho; xla is the reference")
  ap.add_argument("--step-trace", action="store_true", help="per-kernel device time of each variant's decode step")
  ap.add_argument("--no-sweep", action="store_true", help="kernels at their default launch parameters only")
  ap.add_argument("--no-kernels", action="store_true", help="skip the per-kernel trace of the kernels alone")
  ap.add_argument("--cold", action="store_true",
                  help="kernels alone: flush the L2 before each call, so their activations and caches come from HBM "
                       "too (as in the step), not only their weights")
  ap.add_argument("--gemm-configs", action="store_true",
                  help="print the tiles XLA's autotuner chose for each variant's Triton GEMM fusions (from the "
                       "optimised HLO of the step loop; one more compile each)")
  ap.add_argument("--rounds", type=int, default=1,
                  help="time the variants' steps this many times, interleaved (drift between runs on one machine "
                       "hits every variant alike); the table gives the median and the range")
  ap.add_argument("--out", default=os.path.join(os.environ.get("OUT", "/tmp"), "decode_step_trace"))
  args = ap.parse_args(argv)
  variants = ["xla"] + [v for v in args.variants.split(",") if v != "xla"]
  dev = jax.devices()[0]
  name = getattr(dev, "device_kind", str(dev))
  bandwidth, _ = next((p for k, p in L.DEVICE_PEAKS.items() if k in name), L.DEVICE_PEAKS["H100"])
  print(f"device: {name}; jax {jax.__version__}; HBM peak used {bandwidth / 1e12:.2f} TB/s")
  summary = []
  for size, cfg in L.model_configs(args.sizes.split(","), args.tiny).items():
    model = nnx.split(random_model(cfg))
    counts = L.param_counts(model[1])
    floor = (counts["decoder"] + (counts["lm_head"] or counts["embed"])) * 2 / bandwidth
    cache, tok = prefilled(model, cfg, PROMPT)
    results, timers = {}, {}
    for variant in variants:
      spec, *flags = variant.split("+")
      if set(flags) - set(dk.SWITCHES):
        raise SystemExit(f"--variants: {variant!r} has an unknown +flag ({', '.join(dk.SWITCHES)})")
      kernels, _, target = spec.partition("@")
      gd = graph_def(cfg.replace(decode_kernels=kernels))
      one, many = steps_fn(gd, 1), steps_fn(gd, STEPS)
      try:
        with dk.switched(*flags, target=int(target) if target else None):  # read as the two loops are traced
          c1, _, logits = one(model[1], cache, tok)
          t1 = median_seconds(lambda: one(model[1], cache, tok))
          tn = median_seconds(lambda: many(model[1], cache, tok))
          if args.gemm_configs:  # traced again here, under this variant's switches
            P.print_triton_fusions(P.triton_fusions(many.lower(model[1], cache, tok).compile().as_text()),
                                   f"[{size}] {variant} step loop")
        timers[variant] = (one, many)
      except Exception as e:  # noqa: BLE001 - e.g. a kernel Triton cannot compile: report it, still trace the rest
        print(f"[{size}] {variant}: FAILED {type(e).__name__}: {str(e)[:2000]}", flush=True)
        continue
      per_step = (tn - t1) / (STEPS - 1)
      print(f"[{size}] {variant}: {STEPS} steps {tn * 1e3:.2f} ms, 1 step {t1 * 1e3:.2f} ms -> "
            f"{per_step * 1e3:.3f} ms per step (floor {floor * 1e3:.3f})", flush=True)
      errors = (float("nan"),) * 3 + (True,)
      if variant != "xla" and "xla" in results:
        cx, lx = results["xla"][:2]
        errors = (rel(logits, lx), rel(c1.keys[:, :, PROMPT], cx.keys[:, :, PROMPT]),
                  rel(c1.values[:, :, PROMPT], cx.values[:, :, PROMPT]), bool(jnp.argmax(logits) == jnp.argmax(lx)))
        print(f"[{size}] {variant} vs xla, one step: logits rel err {errors[0]:.3g}, new k row {errors[1]:.3g}, "
              f"v row {errors[2]:.3g}, same greedy token {errors[3]}")
      results[variant] = (c1, logits, per_step)
      summary.append((size, variant, [per_step], floor, errors[0], errors[3]))
      if args.step_trace:
        rows = step_kernel_table(lambda: many(model[1], cache, tok), 3, os.path.join(args.out, f"{size}_{variant}"))
        total = sum(r[1] for r in rows)
        print(f"\n### [{size}] {variant}: device time per decode step ({total:.0f} us in kernels)\n")
        print("| kernel | us per step | per step | us each |")
        print("|---|---:|---:|---:|")
        for kernel, us, count in rows[:16]:
          print(f"| {kernel[:90]} | {us:.1f} | {count} | {us / max(count, 1):.2f} |")
        print(flush=True)
    for _ in range(args.rounds - 1):
      for row in summary:
        if row[0] == size and row[1] in timers:
          row[2].append(step_seconds(*timers[row[1]], model[1], cache, tok))
    if not args.no_kernels:
      rows = trace_kernels(kernel_cases(cfg, not args.no_sweep and not args.tiny), bandwidth,
                           os.path.join(args.out, size), cold=args.cold)
      inputs = "L2 flushed before each call" if args.cold else "weights from HBM"
      print(f"\n### [{size}] fused kernels alone on {name} (median device time of 20 calls, {inputs})\n")
      print("| kernel | launch | us | GB/s | of HBM peak |")
      print("|---|---|---:|---:|---:|")
      for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]:.2f} | {r[3]:.0f} | {r[4]:.0%} |")
      print(f"\n### [{size}] fastest launch per kernel\n")
      print("| kernel | launch | us | of HBM peak |")
      print("|---|---|---:|---:|")
      for kernel in dict.fromkeys(r[0] for r in rows):
        best = min((r for r in rows if r[0] == kernel), key=lambda r: r[2])
        print(f"| {kernel} | {best[1]} | {best[2]:.2f} | {best[4]:.0%} |")
    model = cache = results = timers = None  # free the weights before the next size
    jax.clear_caches()
  print(f"\n### Batch-1 decode step on {name} (random bf16 weights, prompt {PROMPT} tokens)\n")
  print(f"| model | decode kernels | ms/step (median of {args.rounds}) | range | / XLA | floor ms/step "
        "| logits rel err vs XLA | same token |")
  print("|---|---|---:|---|---:|---:|---:|---|")
  base = {size: statistics.median(times) for size, variant, times, *_ in summary if variant == "xla"}
  for size, variant, times, floor, err, same in summary:
    per_step = statistics.median(times)
    ratio = per_step / base[size] if size in base else float("nan")
    err_cell = "-" if variant == "xla" else f"{err:.3g}"  # the reference itself
    print(f"| {size} | {variant} | {per_step * 1e3:.3f} | {min(times) * 1e3:.3f}-{max(times) * 1e3:.3f} | "
          f"{ratio:.2f} | {floor * 1e3:.3f} | {err_cell} | {same} |")


if __name__ == "__main__":
  main()
