"""Does each sampler call re-record XLA's command buffers (CUDA graphs), and why?

Session 48's profile of the 2B batch-64 call (H200, `profile_sampler.py --prefill-kernels mosaic`) had the device
idle 8.6 / 25.2 ms after the first kernels of a call while the host was in `Thunks::Initialize`
(`command_buffer::initialize`: 22.7 ms). XLA records a command buffer at initialize only when it was never recorded
(created, or evicted: building any new GPU executable evicts every other executable's command buffers) and
re-records at execute when an allocation it captured moved (`command_buffer_thunk.cc`). `XLA_FLAGS` changing the
update mode or the captured kinds moved nothing end to end (RESULTS.md, session 48), so this counts, per call, what
XLA logs at `TF_CPP_VMODULE=command_buffer_thunk=3`: command buffers launched (a call whose kernels are not in
graphs launches each kernel itself: session 48's `vision_call="ahead"` held the host 12.3 ms of a 15.4 ms batch-1
call against 3.4 of 16.8 joint), recorded at initialize and their host time, re-recorded at execute, evictions; and the jit compiles (`jax.monitoring`) in the same window, one of which
would explain an eviction.

Each case runs in a child process (the logging is set before jax starts), the sampler warmed up by one call, then
`--calls` timed calls:

  python benchmarks/command_buffers.py --cases 1x6,64x20 --prefill-kernels mosaic --tokenizer .bench_tok  # GPU
  python benchmarks/command_buffers.py --tiny --cases 1x6      # CPU smoke test (no command buffers: zeros)
"""

from __future__ import annotations

import argparse
import collections
import os
import re
import subprocess
import sys
import time

MARK = "@@command_buffers"
# XLA's VLOG lines (command_buffer_thunk.cc) -> this table's column, and the "in N us" they carry.
PATTERNS = {
    "launched": re.compile(r"Execute command buffer on device"),  # graph launches (a loop body's: one a step)
    "recorded at initialize": re.compile(r"Initialized command buffer on device"),
    "re-recorded at execute": re.compile(r"Updated command buffer in"),
    "evictions": re.compile(r"Evicted \d+ command buffer"),
}
MICROS = re.compile(r" in (\d+) (?:μs|us)")


def child(args) -> None:
  import jax

  sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
  sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
  import latency as L
  from endovla_jax.model import processor as proc
  from endovla_jax.model import sampling

  compiles = collections.Counter()
  jax.monitoring.register_event_duration_secs_listener(
      lambda name, _secs, **_: compiles.update([name]) if name.endswith("backend_compile_duration") else None)
  batch_size, new_tokens = map(int, args.case.split("x"))
  cfg = next(iter(L.model_configs([args.size], args.tiny).values())).replace(
      attention=args.attention, prefill_kernels=args.prefill_kernels)
  grid = (1, 8, 8) if args.tiny else proc.image_grid_thw(L.FRAME, L.FRAME, proc.ImageProcessorConfig())
  ids_t, _ = L.prompt_ids(cfg, L.find_tokenizer(args.tokenizer), grid)
  batch = L.device_batch(L.build_batch(cfg, ids_t, grid, batch_size))
  sampler = sampling.Sampler(L.jax_model(cfg), L.exact_tokens_config(new_tokens, 0), vision_call=args.vision_call)
  key = jax.random.key(0)
  jax.block_until_ready(sampler(batch, key))  # compile + first recording
  for i in range(args.calls):
    before = sum(compiles.values())
    print(f"{MARK} start {i}", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    jax.block_until_ready(sampler(batch, key))
    ms = (time.perf_counter() - t0) * 1e3
    print(f"{MARK} end {i} {ms:.2f} {sum(compiles.values()) - before}", file=sys.stderr, flush=True)


def parse(log: str) -> list[dict]:
  """One row per timed call from the child's stderr: the marks' times and compiles, the VLOG lines between."""
  rows, row = [], None
  for line in log.splitlines():
    if line.startswith(f"{MARK} start"):
      row = {name: 0 for name in PATTERNS} | {"initialize us": 0, "execute us": 0}
    elif line.startswith(f"{MARK} end") and row is not None:
      _, _, i, ms, n_compiles = line.split()
      rows.append(row | {"call": int(i), "ms": float(ms), "compiles": int(n_compiles)})
      row = None
    elif row is not None:
      for name, pattern in PATTERNS.items():
        if pattern.search(line):
          row[name] += 1
          micros = MICROS.search(line)
          if micros and name in ("recorded at initialize", "re-recorded at execute"):
            row["initialize us" if name == "recorded at initialize" else "execute us"] += int(micros.group(1))
  return rows


def main(argv=None) -> None:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--size", default="2b", choices=("2b", "7b"))
  p.add_argument("--tiny", action="store_true", help="tiny fp32 model (CPU smoke test)")
  p.add_argument("--cases", default="1x6,64x20", help="comma list of BATCHxNEW_TOKENS")
  p.add_argument("--attention", default="cudnn")
  p.add_argument("--prefill-kernels", default="xla")
  p.add_argument("--vision-call", default="auto")
  p.add_argument("--calls", type=int, default=4)
  p.add_argument("--tokenizer", default=None)
  p.add_argument("--timeout", type=int, default=240, help="seconds per case")
  p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
  p.add_argument("--case", default=None, help=argparse.SUPPRESS)
  args = p.parse_args(argv)
  if args.attention == "cudnn" and args.tiny:
    args.attention = "xla"
  if args.child:
    return child(args)
  env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="0", TF_CPP_VMODULE="command_buffer_thunk=3")
  results = []
  for case in args.cases.split(","):
    cmd = [sys.executable, os.path.abspath(__file__), "--child", "--case", case, "--size", args.size,
           "--attention", args.attention, "--prefill-kernels", args.prefill_kernels,
           "--vision-call", args.vision_call, "--calls", str(args.calls)]
    cmd += ["--tiny"] if args.tiny else []
    cmd += ["--tokenizer", args.tokenizer] if args.tokenizer else []
    try:
      proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=args.timeout)
    except subprocess.TimeoutExpired as e:
      print(f"{case}: timed out after {args.timeout} s", flush=True)
      log = e.stderr.decode() if isinstance(e.stderr, bytes) else (e.stderr or "")
    else:
      log = proc.stderr
      if proc.returncode:
        print(f"{case}: exit {proc.returncode}\n{log[-3000:]}", flush=True)
    n_vlog = sum("command_buffer_thunk" in line for line in log.splitlines())
    print(f"{case}: {n_vlog} command_buffer_thunk log lines", flush=True)
    results += [(case, row) for row in parse(log)]
  print(f"\n| case | call | ms | compiles | {' | '.join(PATTERNS)} | initialize us | execute us |")
  print("|---|---:|---:|---:|" + "---:|" * (len(PATTERNS) + 2))
  for case, row in results:
    print(f"| {case} | {row['call']} | {row['ms']:.2f} | {row['compiles']} | "
          + " | ".join(str(row[name]) for name in PATTERNS) + f" | {row['initialize us']} | {row['execute us']} |")


if __name__ == "__main__":
  main()
