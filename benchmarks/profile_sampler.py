"""Where the sampler's time goes on the device: a profiler trace of `latency.py`'s case, summarised per kernel.

Runs one case (model size, batch, new tokens, attention, exit check) like `latency.py`, then traces `--calls`
generate calls with `jax.profiler` (Perfetto JSON) and prints, from the trace:
  - per call: wall time, device busy time (union of kernel intervals on the device's streams), kernel count;
  - the kernels by total device time (name, count per call, mean us, share of busy time).
Busy close to wall: the kernels themselves are slow (look at the top of the table). Busy far below wall: the
device waits for the host (launch-bound or synchronising), and fewer/larger kernels or CUDA graphs are the lever.

  python benchmarks/profile_sampler.py --size 2b --batch 1 --new-tokens 20 --attention cudnn --tokenizer DIR
  python benchmarks/profile_sampler.py --tiny                     # CPU smoke test (host "device" events)
The raw trace is kept under --out (default $OUT or /tmp/profile_sampler) for Perfetto / TensorBoard.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import sys
import time

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import latency as L  # noqa: E402

from endovla_jax.model import processor as proc  # noqa: E402
from endovla_jax.model import sampling  # noqa: E402


def load_trace(log_dir: str) -> list[dict]:
  paths = sorted(glob.glob(os.path.join(log_dir, "**", "*.trace.json.gz"), recursive=True)
                 + glob.glob(os.path.join(log_dir, "**", "perfetto_trace.json.gz"), recursive=True))
  if not paths:
    raise FileNotFoundError(f"no trace JSON under {log_dir}")
  with gzip.open(paths[-1], "rt") as f:
    data = json.load(f)
  return data["traceEvents"] if isinstance(data, dict) else data


def device_kernel_events(events: list[dict]) -> list[dict]:
  """Complete events on the accelerator's stream threads (process named like /device:GPU:0)."""
  names = {e["pid"]: e.get("args", {}).get("name", "") for e in events
           if e.get("ph") == "M" and e.get("name") == "process_name"}
  device_pids = {pid for pid, n in names.items() if re.search(r"/device:(GPU|TPU)", n)}
  print("trace processes:", "; ".join(f"{n}{' (device)' if p in device_pids else ''}" for p, n in names.items()))
  if not device_pids:  # CPU: XLA's host "device" ops run on the TFRT / XLA CPU threads
    device_pids = {pid for pid, n in names.items() if "host" in n.lower()}
  return [e for e in events if e.get("ph") == "X" and e.get("pid") in device_pids and e.get("dur", 0) > 0]


def busy_us(intervals: list[tuple[float, float]]) -> float:
  """Length of the union of [start, end) intervals."""
  total, end = 0.0, -np.inf
  for s, e in sorted(intervals):
    if s > end:
      total += e - s
      end = e
    elif e > end:
      total += e - end
      end = e
  return total


def summarise(kernels: list[dict], calls: list[tuple[float, float]], top: int) -> None:
  per_call = []
  for lo, hi in calls:
    ks = [e for e in kernels if lo <= e["ts"] < hi]
    per_call.append((hi - lo, busy_us([(e["ts"], e["ts"] + e["dur"]) for e in ks]), len(ks)))
  print("\n| call | wall ms | device busy ms | busy / wall | kernels |")
  print("|---:|---:|---:|---:|---:|")
  for i, (wall, busy, n) in enumerate(per_call):
    print(f"| {i} | {wall / 1e3:.2f} | {busy / 1e3:.2f} | {busy / max(wall, 1e-9):.2f} | {n} |")
  inside = [e for e in kernels if any(lo <= e["ts"] < hi for lo, hi in calls)]
  by_name = collections.defaultdict(list)
  for e in inside:
    by_name[e["name"]].append(e["dur"])
  total = sum(sum(v) for v in by_name.values()) or 1.0
  print(f"\n| kernel (top {top} by device time) | per call | mean us | share |")
  print("|---|---:|---:|---:|")
  for name, durs in sorted(by_name.items(), key=lambda kv: -sum(kv[1]))[:top]:
    print(f"| {name[:90]} | {len(durs) / len(calls):.1f} | {np.mean(durs):.1f} | {sum(durs) / total:.1%} |")


def main(argv: list[str] | None = None) -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--size", default="2b", choices=["2b", "7b"])
  ap.add_argument("--tiny", action="store_true", help="tiny fp32 model (CPU smoke test)")
  ap.add_argument("--batch", type=int, default=1)
  ap.add_argument("--new-tokens", type=int, default=20)
  ap.add_argument("--attention", default="xla")
  ap.add_argument("--exit-check-interval", type=int, default=0)
  ap.add_argument("--calls", type=int, default=3)
  ap.add_argument("--top", type=int, default=25)
  ap.add_argument("--tokenizer", default=None)
  ap.add_argument("--out", default=os.path.join(os.environ.get("OUT", "/tmp"), "profile_sampler"))
  args = ap.parse_args(argv)

  cfg = next(iter(L.model_configs([args.size], args.tiny).values())).replace(attention=args.attention)
  grid = (1, 8, 8) if args.tiny else proc.image_grid_thw(L.FRAME, L.FRAME, proc.ImageProcessorConfig())
  ids_t, source = L.prompt_ids(cfg, L.find_tokenizer(args.tokenizer), grid)
  batch = L.device_batch(L.build_batch(cfg, ids_t, grid, args.batch))
  sampler = sampling.Sampler(L.jax_model(cfg), L.exact_tokens_config(args.new_tokens, args.exit_check_interval))
  key = jax.random.key(0)
  for _ in range(3):  # compile + warm up
    jax.block_until_ready(sampler(batch, key))
  print(f"{jax.devices()[0].device_kind}: {args.size if not args.tiny else 'tiny'} B={args.batch} "
        f"N={args.new_tokens} attention={args.attention} exit check {args.exit_check_interval}; prompt {len(ids_t)} "
        f"tokens ({source}); XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")
  os.makedirs(args.out, exist_ok=True)
  marks = []
  with jax.profiler.trace(args.out, create_perfetto_trace=True):
    for i in range(args.calls):
      with jax.profiler.TraceAnnotation(f"generate_call_{i}"):
        t0 = time.perf_counter()
        jax.block_until_ready(sampler(batch, key))
        marks.append(time.perf_counter() - t0)
  events = load_trace(args.out)
  calls = sorted((e["ts"], e["ts"] + e["dur"]) for e in events
                 if e.get("ph") == "X" and str(e.get("name", "")).startswith("generate_call_"))
  print("host-timed calls (ms):", ", ".join(f"{m * 1e3:.2f}" for m in marks))
  summarise(device_kernel_events(events), calls, args.top)


if __name__ == "__main__":
  main()
