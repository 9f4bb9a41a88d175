"""Where the sampler's time goes on the device: a profiler trace of `latency.py`'s case, summarised per kernel.

Runs one case (model size, batch, new tokens, attention, exit check, single-row matmul) like `latency.py`, then
traces `--calls` generate calls with `jax.profiler` (Perfetto JSON) and prints, from the trace:
  - per call: wall time, device busy time (union of kernel intervals on the device's streams), kernel count;
  - the kernels by total device time (name, count per call, mean us, share of busy time).
With `--phases` it also traces the vision tower alone and the decoder prefill alone (latency.py's phase
functions) and prints the same two tables for each, so the prefill's kernels are seen apart from the decode loop's.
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
import tempfile
import time

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import latency as L  # noqa: E402
from command_buffers import described_kernels  # noqa: E402

from endovla_jax.model import processor as proc  # noqa: E402
from endovla_jax.model.config import (BATCHED_DECODE_ATTENTION, DECODE_KERNELS, PREFILL_KERNELS,  # noqa: E402
                                      SINGLE_ROW_MATMULS, Qwen2VLConfig)
from endovla_jax.model import decode_kernels, sampling  # noqa: E402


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


def timeline(intervals: list[tuple[float, float]], lo: float) -> tuple[float, float, list[tuple[float, float]]]:
  """One walk over [start, end) kernel intervals of a call starting at `lo`: (device busy time = length of their
  union, idle time from `lo` to the first kernel, [(offset from lo, length)] of the idle gaps between kernels,
  longest first), all in us."""
  if not intervals:
    return 0.0, 0.0, []
  intervals = sorted(intervals)
  gaps, end = [], intervals[0][1]
  for s, e in intervals[1:]:
    if s > end:
      gaps.append((end - lo, s - end))
    end = max(end, e)
  busy = end - intervals[0][0] - sum(g for _, g in gaps)
  return busy, intervals[0][0] - lo, sorted(gaps, key=lambda g: -g[1])


def triton_fusions(hlo_text: str) -> collections.Counter:
  """(output shape, fusion kind, tiling) of every Triton fusion in an optimised HLO module's text, counted: the
  tiles XLA's autotuner chose (`triton_gemm_config`: block_m / n / k, split_k, stages, warps; or the generic
  emitter's `block_level_fusion_config`), e.g. to give a Pallas kernel of the same product the same launch. Library
  GEMMs (cuBLAS / cuDNN custom calls) come as (shape, call target, "{}")."""
  decoder, found = json.JSONDecoder(), collections.Counter()
  for line in hlo_text.splitlines():
    library = re.search(r'custom_call_target="(__cublas[^"]*|__cudnn[^"]*)"', line)
    if library and " = " in line:  # a GEMM XLA gave to cuBLAS (or cuDNN): listed too, so no table comes out empty
      shape = line.split(" = ", 1)[1].split(" custom-call(", 1)[0].strip()
      found[shape, library.group(1), "{}"] += 1
      continue
    if " fusion(" not in line or "backend_config=" not in line or " = " not in line:
      continue
    try:
      config, _ = decoder.raw_decode(line, line.index("backend_config=") + len("backend_config="))
    except ValueError:
      continue
    fusion = config.get("fusion_backend_config", {}) if isinstance(config, dict) else {}
    kind = fusion.get("kind", "")
    if "triton" not in kind:
      continue
    tiling = fusion.get("triton_gemm_config") or fusion.get("block_level_fusion_config") or {}
    shape = line.split(" = ", 1)[1].split(" fusion(", 1)[0].strip()
    found[shape, kind, json.dumps(tiling, sort_keys=True)] += 1
  return found


def print_triton_fusions(found: collections.Counter, title: str) -> None:
  print(f"\n### {title}: XLA's Triton fusions and library GEMMs (output shape, kind, tiling)\n")
  print("| count | output | kind | tiling |")
  print("|---:|---|---|---|")
  for (shape, kind, tiling), count in sorted(found.items(), key=lambda kv: -kv[1]):
    print(f"| {count} | `{shape}` | {kind} | `{tiling}` |")
  if not found:
    print("| 0 | - | no Triton fusion and no cuBLAS / cuDNN call in the module's text | - |")


def summarise(kernels: list[dict], calls: list[tuple[float, float]], top: int, title: str = "call",
              what: dict[str, str] | None = None) -> None:
  per_call = []
  for lo, hi in calls:
    ks = [e for e in kernels if lo <= e["ts"] < hi]
    spans = [(e["ts"], e["ts"] + e["dur"]) for e in ks]
    busy, lead, gaps = timeline(spans, lo)
    per_call.append((hi - lo, busy, len(ks), lead, gaps))
  print(f"\n| {title} | wall ms | device busy ms | busy / wall | kernels | idle before 1st kernel ms | "
        "idle between kernels ms | longest gaps (at ms: ms) |")
  print("|---:|---:|---:|---:|---:|---:|---:|---|")
  for i, (wall, busy, n, lead, gaps) in enumerate(per_call):
    longest = ", ".join(f"{at / 1e3:.1f}: {g / 1e3:.2f}" for at, g in gaps[:4])
    print(f"| {i} | {wall / 1e3:.2f} | {busy / 1e3:.2f} | {busy / max(wall, 1e-9):.2f} | {n} | {lead / 1e3:.2f} | "
          f"{sum(g for _, g in gaps) / 1e3:.2f} | {longest} |")
  inside = [e for e in kernels if any(lo <= e["ts"] < hi for lo, hi in calls)]
  by_name = collections.defaultdict(list)
  for e in inside:
    by_name[e["name"]].append(e["dur"])
  total = sum(sum(v) for v in by_name.values()) or 1.0
  column = "" if what is None else " what (optimised HLO) |"
  print(f"\n| kernel (top {top} by device time) | per call | mean us | share |{column}")
  print("|---|---:|---:|---:|" + ("---|" if what is not None else ""))
  for name, durs in sorted(by_name.items(), key=lambda kv: -sum(kv[1]))[:top]:
    row = f"| {name[:90]} | {len(durs) / len(calls):.1f} | {np.mean(durs):.1f} | {sum(durs) / total:.1%} |"
    print(row + ("" if what is None else f" {what.get(name.replace('.', '_'), '-')[:240]} |"))


def main(argv: list[str] | None = None) -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--size", default="2b", choices=["2b", "7b"])
  ap.add_argument("--tiny", action="store_true", help="tiny fp32 model (CPU smoke test)")
  ap.add_argument("--batch", type=int, default=1)
  ap.add_argument("--new-tokens", type=int, default=20)
  ap.add_argument("--attention", default="xla")
  ap.add_argument("--exit-check-interval", type=int, default=0)
  ap.add_argument("--single-row-matmul", default=Qwen2VLConfig.single_row_matmul,
                  help=f"Qwen2VLConfig.single_row_matmul: {', '.join(SINGLE_ROW_MATMULS)}")
  ap.add_argument("--decode-kernels", default=Qwen2VLConfig.decode_kernels,
                  help=f"Qwen2VLConfig.decode_kernels: {', '.join(DECODE_KERNELS)}, +switch for each of "
                       f"decode_kernels.SWITCHES to set while the sampler is traced (e.g. auto+rowswrite)")
  ap.add_argument("--prefill-kernels", default=Qwen2VLConfig.prefill_kernels, choices=PREFILL_KERNELS,
                  help="Qwen2VLConfig.prefill_kernels")
  ap.add_argument("--batched-decode-attention", default=Qwen2VLConfig.batched_decode_attention,
                  choices=BATCHED_DECODE_ATTENTION, help="Qwen2VLConfig.batched_decode_attention")
  ap.add_argument("--phases", action="store_true", help="also trace the vision tower and the prefill alone")
  ap.add_argument("--hlo-what", action="store_true",
                  help="dump the optimised HLO and say what each listed kernel is (its fusion's main ops)")
  ap.add_argument("--calls", type=int, default=3)
  ap.add_argument("--top", type=int, default=25)
  ap.add_argument("--tokenizer", default=None)
  ap.add_argument("--out", default=os.path.join(os.environ.get("OUT", "/tmp"), "profile_sampler"))
  args = ap.parse_args(argv)
  dump_dir = None
  if args.hlo_what:  # read when the backend starts, i.e. below
    dump_dir = tempfile.mkdtemp(prefix="profile_sampler_hlo_")
    os.environ["XLA_FLAGS"] = (f"{os.environ.get('XLA_FLAGS', '')} --xla_dump_to={dump_dir} --xla_dump_hlo_as_text "
                               "--xla_dump_hlo_module_re=run").strip()
  kernels_form, *switches = args.decode_kernels.split("+")

  cfg = next(iter(L.model_configs([args.size], args.tiny).values())).replace(
      attention=args.attention, single_row_matmul=args.single_row_matmul, decode_kernels=kernels_form,
      prefill_kernels=args.prefill_kernels, batched_decode_attention=args.batched_decode_attention)
  grid = (1, 8, 8) if args.tiny else proc.image_grid_thw(L.FRAME, L.FRAME, proc.ImageProcessorConfig())
  ids_t, source = L.prompt_ids(cfg, L.find_tokenizer(args.tokenizer), grid)
  batch_np = L.build_batch(cfg, ids_t, grid, args.batch)
  batch = L.device_batch(batch_np)
  model = L.jax_model(cfg)
  sampler = sampling.Sampler(model, L.exact_tokens_config(args.new_tokens, args.exit_check_interval))
  key = jax.random.key(0)
  phases = {"generate": lambda: sampler(batch, key)}
  if args.phases:
    fns, state = L.phase_fns(model, batch_np)
    phases.update({name: (lambda fn=fn: fn(state)) for name, fn in fns.items()})
  with decode_kernels.switched(*switches):  # read as the sampler is traced (its first call)
    for fn in phases.values():  # compile + warm up
      for _ in range(3):
        jax.block_until_ready(fn())
  what = None
  if dump_dir is not None:
    what = described_kernels(glob.glob(os.path.join(dump_dir, "*after_optimizations.txt")))
  print(f"{jax.devices()[0].device_kind}: {args.size if not args.tiny else 'tiny'} B={args.batch} "
        f"N={args.new_tokens} attention={args.attention} exit check {args.exit_check_interval} single-row "
        f"{args.single_row_matmul} decode kernels {args.decode_kernels} prefill kernels {args.prefill_kernels} "
        f"batched decode attention {args.batched_decode_attention}; prompt {len(ids_t)} tokens ({source}); XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")
  os.makedirs(args.out, exist_ok=True)
  marks = collections.defaultdict(list)
  with jax.profiler.trace(args.out, create_perfetto_trace=True):
    for name, fn in phases.items():
      for i in range(args.calls):
        with jax.profiler.TraceAnnotation(f"{name}_call_{i}"):
          t0 = time.perf_counter()
          jax.block_until_ready(fn())
          marks[name].append(time.perf_counter() - t0)
  events = load_trace(args.out)
  kernels = device_kernel_events(events)
  kernel_ids = {id(e) for e in kernels}
  host = [e for e in events if e.get("ph") == "X" and id(e) not in kernel_ids and e.get("dur", 0) > 0]
  for name in phases:
    calls = sorted((e["ts"], e["ts"] + e["dur"]) for e in events
                   if e.get("ph") == "X" and str(e.get("name", "")).startswith(f"{name}_call_"))
    print(f"\n## {name}: host-timed calls (ms):", ", ".join(f"{m * 1e3:.2f}" for m in marks[name]))
    summarise(kernels, calls, args.top, title=f"{name} call", what=what)
    if calls:  # what the host does during the last call (nested events: each row is one span, longest first)
      lo, hi = calls[-1]
      spans = sorted((e for e in host if lo <= e["ts"] < hi), key=lambda e: -e["dur"])[:args.top]
      print(f"\n| host event in {name} call {len(calls) - 1} (longest {args.top}) | starts at ms | ms |")
      print("|---|---:|---:|")
      for e in spans:
        print(f"| {str(e['name'])[:90]} | {(e['ts'] - lo) / 1e3:.2f} | {e['dur'] / 1e3:.2f} |")


if __name__ == "__main__":
  main()
