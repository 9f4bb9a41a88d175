"""Does each sampler call re-record XLA's command buffers (CUDA graphs), and why?

Session 48's profile of the 2B batch-64 call (H200, `profile_sampler.py --prefill-kernels mosaic`) had the device
idle 8.6 / 25.2 ms after the first kernels of a call while the host was in `Thunks::Initialize`
(`command_buffer::initialize`: 22.7 ms). XLA records a command buffer at initialize only when it was never recorded
(created, or evicted: building any new GPU executable evicts every other executable's command buffers) and
re-records at execute when an allocation it captured moved (`command_buffer_thunk.cc`). `XLA_FLAGS` changing the
update mode or the captured kinds moved nothing end to end (RESULTS.md, session 48), so this counts, per call, what
XLA logs at `TF_CPP_VMODULE=command_buffer_thunk=3`: command buffers launched (a call whose kernels are not in
graphs launches each kernel itself: session 48's `vision_call="ahead"` held the host 12.3 ms of a 15.4 ms batch-1
call against 3.4 of 16.8 joint), recorded at initialize and their host time, re-recorded at execute, evictions;
and the jit compiles (`jax.monitoring`) in the same window, one of which would explain an eviction.

Each case runs in a child process (the logging is set before jax starts), the sampler warmed up by one call, then
`--calls` timed calls. With `--hlo-census` the child also dumps the sampler's optimised HLO, and for each decode
loop (a `while` body) this prints its instructions by opcode and fusion kind and lists its copies and in-place
updates: the same profile put 1318 `MemcpyD2D` in each 2B batch-64 call, two per layer and step.

  python benchmarks/command_buffers.py --cases 1x6,64x20 --prefill-kernels mosaic --tokenizer .bench_tok  # GPU
  python benchmarks/command_buffers.py --tiny --cases 1x6 --hlo-census   # CPU smoke test (no command buffers)
"""

from __future__ import annotations

import argparse
import collections
import glob
import math
import os
import re
import subprocess
import sys
import tempfile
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
  sampler = sampling.Sampler(L.jax_model(cfg), L.exact_tokens_config(new_tokens, 0, args.cache_layout),
                             vision_call=args.vision_call)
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


HLO_COMPUTATION = re.compile(r"^(?:ENTRY )?%?([\w.\-]+) .*\{\s*$")
HLO_NAME = re.compile(r"^\s+(?:ROOT )?%?([\w.\-]+) = ")
HLO_WHILE_BODY = re.compile(r"\bwhile\(.*\bbody=%?([\w.\-]+)")
HLO_FUSION_KIND = re.compile(r"\bkind=(k\w+)")
LISTED = ("copy", "copy-start", "dynamic-update-slice")  # what can become a memcpy, listed one by one


def hlo_opcode(line: str) -> str | None:
  """The opcode of one HLO instruction line: the identifier before '(' after the result type (a tuple type is
  skipped by its balanced parentheses)."""
  match = HLO_NAME.match(line)
  if not match:
    return None
  rest = line[match.end():]
  if rest.startswith("("):
    depth = 0
    for i, ch in enumerate(rest):
      depth += {"(": 1, ")": -1}.get(ch, 0)
      if depth == 0:
        rest = rest[i + 1:]
        break
  else:
    rest = rest.split(" ", 1)[1] if " " in rest else ""
  opcode = re.match(r"\s*([\w\-]+)\(", rest)
  return opcode.group(1) if opcode else None


def hlo_computations(text: str) -> dict[str, list[str]]:
  """An HLO module's computations: name -> its instruction lines."""
  computations, current = {}, None
  for line in text.splitlines():
    header = HLO_COMPUTATION.match(line)
    if header:
      current = header.group(1)
      computations[current] = []
    elif current is not None and line.strip() == "}":
      current = None
    elif current is not None:
      computations[current].append(line)
  return computations


# Instructions a fusion's description leaves out: plumbing, not work.
_PLUMBING = {"parameter", "constant", "bitcast", "get-tuple-element", "tuple", "broadcast", "reshape", "iota"}
HLO_CALLS = re.compile(r"\bcalls=%?([\w.\-]+)")
HLO_TARGET = re.compile(r'custom_call_target="([^"]+)"')


def fusion_descriptions(text: str) -> dict[str, str]:
  """What each fusion and custom call of an optimised HLO module does, keyed by the kernel name a profiler shows
  (the instruction's name with '.' as '_'): its kind, output type and the fused computation's main opcodes, e.g.
  "kLoop bf16[64,1,1536]: add x2, multiply" (a custom call: its target)."""
  computations, out = hlo_computations(text), {}
  for lines in computations.values():
    for line in lines:
      name, opcode = HLO_NAME.match(line), hlo_opcode(line)
      if not name or opcode not in ("fusion", "custom-call"):
        continue
      result = line.split(" = ", 1)[1]
      result = result[:result.index(f" {opcode}(")] if f" {opcode}(" in result else result[:40]
      result = re.sub(r"\{[^{}]*\}", "", result)  # layouts
      if opcode == "custom-call":
        target = HLO_TARGET.search(line)
        what = f"custom-call {target.group(1) if target else '?'} {result[:60]}"
      else:
        kind, calls = HLO_FUSION_KIND.search(line), HLO_CALLS.search(line)
        ops = collections.Counter(op for op in map(hlo_opcode, computations.get(calls.group(1), []) if calls else [])
                                  if op and op not in _PLUMBING)
        body = ", ".join(f"{op} x{n}" if n > 1 else op for op, n in ops.most_common(5))
        what = f"{kind.group(1) if kind else 'fusion'} {result[:60]}: {body}"
      out.setdefault(name.group(1).replace(".", "_"), what)
  return out


def described_kernels(paths: list[str]) -> dict[str, str]:
  """Kernel name -> what it does (`fusion_descriptions`) over the optimised HLO modules at `paths`. XLA names
  fusions per module, so two modules (e.g. the vision tower's call and the decoder's) can both have a
  "loop_add_fusion_27": such a name gets every module's description, as "one of: A || B"."""
  found = collections.defaultdict(list)
  for path in sorted(paths):
    with open(path) as f:
      for name, description in fusion_descriptions(f.read()).items():
        if description not in found[name]:
          found[name].append(description)
  return {name: ds[0] if len(ds) == 1 else "one of: " + " || ".join(ds) for name, ds in found.items()}


def hlo_census(text: str) -> list[tuple[str, collections.Counter, list[str]]]:
  """For each while body of an optimised HLO module: (its name, instructions by opcode, fusions also by kind,
  the copy / in-place update lines). Fused computations are not entered: a body's instructions are its thunks."""
  computations = hlo_computations(text)
  bodies = [m.group(1) for lines in computations.values() for line in lines if (m := HLO_WHILE_BODY.search(line))]
  out = []
  for body in dict.fromkeys(bodies):
    counts, listed = collections.Counter(), []
    for line in computations.get(body, []):
      opcode = hlo_opcode(line)
      if opcode is None:
        continue
      kind = HLO_FUSION_KIND.search(line) if opcode == "fusion" else None
      counts[f"fusion {kind.group(1)}" if kind else opcode] += 1
      name = line.split(" = ")[0].replace("_", "-")
      if opcode in LISTED or (opcode == "fusion" and "dynamic-update-slice" in name):
        listed.append(line.strip()[:220])
    out.append((body, counts, listed))
  return out


HLO_BETA = re.compile(r'"beta":\s*"?([0-9.eE+\-]+)')


def _entry_name(text: str, what: str) -> str:
  """The name of an optimised HLO module's ENTRY computation (a key of `hlo_computations(text)`)."""
  entry = next((m.group(1) for line in text.splitlines() if line.startswith("ENTRY")
                and (m := HLO_COMPUTATION.match(line))), None)
  if entry is None:
    raise ValueError(f"{what}: no ENTRY computation in the HLO text")
  return entry


def _adds_c_operand(line: str) -> bool:
  """Whether a cuBLAS call adds its C operand to the product (beta != 0)."""
  beta = HLO_BETA.search(line)
  return bool(beta and float(beta.group(1)))


def entry_census(text: str) -> collections.Counter:
  """An optimised HLO module's ENTRY instructions that launch work: fusions by kind, custom calls by target, a
  cuBLAS call with a C operand (beta != 0: the GEMM adds a matrix to its product) counted apart as
  "<target> (C operand)"."""
  counts = collections.Counter()
  for line in hlo_computations(text)[_entry_name(text, "entry_census")]:
    opcode = hlo_opcode(line)
    if opcode == "fusion":
      kind = HLO_FUSION_KIND.search(line)
      counts["fusion " + (kind.group(1) if kind else "?")] += 1
    elif opcode == "custom-call":
      target = HLO_TARGET.search(line)
      counts[(target.group(1) if target else "?") + (" (C operand)" if _adds_c_operand(line) else "")] += 1
  return counts


_SHAPE = re.compile(r"^\s+(?:ROOT )?%?[\w.\-]+ = \w+\[([^\]]*)\]")
_REF = re.compile(r"(?<![\w=])%([\w.\-]+)")
_GEMM_FUSION = re.compile(r'"kind":"__triton\w*gemm\w*"')


def _elements(line: str) -> int:
  dims = _SHAPE.match(line).group(1)
  return math.prod(int(d) for d in dims.split(",")) if dims else 1


def gemm_inputs(text: str) -> collections.Counter:
  """The ENTRY computation's GEMMs (Triton GEMM fusions, cuBLAS calls) by what they read beyond their two
  operands: "+ residual" (the epilogue reads a matrix of the output's size: a residual add folded in), "+ N
  prologue inputs" (the dot's operands are computed in the fusion from N more arrays: a norm applied on the way
  in, say); a cuBLAS call with a C operand (beta != 0) is "cuBLAS + C matrix"."""
  computations = hlo_computations(text)
  counts = collections.Counter()
  for line in computations[_entry_name(text, "gemm_inputs")]:
    opcode = hlo_opcode(line)
    if opcode == "custom-call" and "__cublas" in line:
      counts["cuBLAS" + (" + C matrix" if _adds_c_operand(line) else "")] += 1
    if opcode != "fusion" or not _GEMM_FUSION.search(line):
      continue
    body = computations[HLO_CALLS.search(line).group(1)]
    operands = {HLO_NAME.match(b).group(1): (hlo_opcode(b), b) for b in body if HLO_NAME.match(b)}
    refs = {name: [r for r in _REF.findall(b.split(" = ", 1)[1]) if r in operands]
            for name, (_, b) in operands.items()}
    dot = next((name for name, (op, _) in operands.items() if op == "dot"), None)
    if dot is None:
      counts["Triton GEMM (its dot nested deeper)"] += 1
      continue
    ancestors, stack = set(), [dot]
    while stack:
      for r in refs[stack.pop()]:
        if r not in ancestors:
          ancestors.add(r)
          stack.append(r)
    params = [name for name, (op, _) in operands.items() if op == "parameter"]
    epilogue = [p for p in params if p not in ancestors]
    prologue_extra = sum(p in ancestors for p in params) - 2
    out = _elements(line)
    what = "Triton GEMM"
    if any(_elements(operands[p][1]) == out for p in epilogue):
      what += " + residual"
    if prologue_extra > 0:
      what += f" + {prologue_extra} prologue inputs"
    counts[what] += 1
  return counts


def print_census(case: str, dump_dir: str) -> None:
  files = sorted(glob.glob(os.path.join(dump_dir, "*after_optimizations.txt")), key=os.path.getsize, reverse=True)
  if not files:
    print(f"{case}: no optimised HLO was dumped in {dump_dir}")
  for path in files:
    for body, counts, listed in hlo_census(open(path).read()):
      print(f"\n{case}: {os.path.basename(path)}, while body {body}: {sum(counts.values())} instructions")
      print("| opcode (fusion kind) | count |\n|---|---:|")
      for opcode, n in counts.most_common():
        print(f"| {opcode} | {n} |")
      for line in listed[:24]:
        print(f"    {line}")
      if len(listed) > 24:
        print(f"    ... {len(listed) - 24} more")


def main(argv=None) -> None:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--size", default="2b", choices=("2b", "7b"))
  p.add_argument("--tiny", action="store_true", help="tiny fp32 model (CPU smoke test)")
  p.add_argument("--cases", default="1x6,64x20", help="comma list of BATCHxNEW_TOKENS")
  p.add_argument("--attention", default="cudnn")
  p.add_argument("--prefill-kernels", default="xla")
  p.add_argument("--vision-call", default="auto")
  p.add_argument("--cache-layout", default="per_layer", help="SamplingConfig.cache_layout: per_layer, stacked")
  p.add_argument("--calls", type=int, default=4)
  p.add_argument("--tokenizer", default=None)
  p.add_argument("--timeout", type=int, default=240, help="seconds per case")
  p.add_argument("--hlo-census", action="store_true", help="also dump the optimised HLO and census the decode loops")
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
           "--vision-call", args.vision_call, "--cache-layout", args.cache_layout, "--calls", str(args.calls)]
    cmd += ["--tiny"] if args.tiny else []
    cmd += ["--tokenizer", args.tokenizer] if args.tokenizer else []
    dump_dir = tempfile.mkdtemp(prefix=f"hlo_{case}_") if args.hlo_census else None
    case_env = env if dump_dir is None else dict(env, XLA_FLAGS=(
        f"{env.get('XLA_FLAGS', '')} --xla_dump_to={dump_dir} --xla_dump_hlo_as_text --xla_dump_hlo_module_re=run"))
    try:
      proc = subprocess.run(cmd, env=case_env, capture_output=True, text=True, timeout=args.timeout)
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
    if dump_dir is not None:
      print_census(case, dump_dir)
  print(f"\n| case | call | ms | compiles | {' | '.join(PATTERNS)} | initialize us | execute us |")
  print("|---|---:|---:|---:|" + "---:|" * (len(PATTERNS) + 2))
  for case, row in results:
    print(f"| {case} | {row['call']} | {row['ms']:.2f} | {row['compiles']} | "
          + " | ".join(str(row[name]) for name in PATTERNS) + f" | {row['initialize us']} | {row['execute us']} |")


if __name__ == "__main__":
  main()
