"""Scale-out on a JAX device mesh: mesh config, logical-axis rules, parameter / batch / activation shardings.

The mesh has three named axes (GSPMD through `jax.jit`; the axes are `AxisType.Auto`, so XLA propagates
shardings between the annotated points):
  data    batch rows (pure data parallelism: weights replicated along it)
  fsdp    batch rows too, and parameter shards (ZeRO-3 style: weights all-gathered per layer, gradients
          reduce-scattered), for models whose weights + optimizer state do not fit one device
  tensor  Megatron-style model parallelism inside a layer (attention heads, MLP hidden units, vocabulary)

Two tables connect the model to the mesh:
  `LINEAR_AXES`,    parameter path -> logical axis names per dimension (e.g. a q_proj kernel is
  `PARAM_AXES`      ("embed", "heads")); LoRA adapters and biases derive theirs from the layer's kernel, so
                    adapters are sharded alike with their base weight, and optimizer moments (whose paths end with
                    the parameter's path) alike with their parameter.
  rules             logical axis name -> mesh axes (`DEFAULT_RULES`, overridable in the config `mesh.rules`).
Why a path table rather than nnx sharding metadata on each `nnx.Param`: the Flax modules mirror transformers one
to one (`hf_io` loads checkpoints by those names) and stay free of parallelism concerns; models built by
`load_pretrained`, adapters attached later by `lora.apply_lora`, and optax states (plain pytrees without nnx
metadata) all get their shardings from the same function of (path, shape); and the whole layout of a model is one
reviewable table next to the rules, in the style of MaxText / big_vision partition rules.

Divisibility: a dimension keeps the longest prefix of its mesh axes whose product divides it and drops the rest
(an axis already used by an earlier dimension of the same array is dropped too), so a dimension that does not
divide its mesh axis is replicated along it instead of erroring: e.g. batch 4 on data=8 runs replicated, 2 KV
heads on tensor=4 are replicated, a 151936-entry vocabulary on tensor=3 is replicated.

Choosing a mesh: data parallelism (the default) is fastest whenever weights + optimizer state fit one device
(LoRA on 2B/7B in bf16 does on 80 GB); fsdp trades an all-gather of every weight per forward pass (per decode
step in the sampler) for memory; tensor splits each layer's matmuls (fast interconnect only).

Activations: model code calls `constrain(x, logical_axes)`, a no-op unless a `ShardingPlan` is active
(`activate(plan)` or a function wrapped by `with_plan(fn, plan)`), in which case it is
`jax.lax.with_sharding_constraint`. The plan is read while tracing, so it must be part of the jitted function's
identity: wrap the function with `with_plan` before `jax.jit` (never jit once and call under different plans).

Multi-host: every process runs the same program over the global mesh (`jax.devices()` after
`initialize_distributed`); `put` builds global arrays from host data that every process holds in full (the
training loop computes the same batch indices on every host), and `to_host` gathers sharded outputs.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import functools
import math
import os
import re
from dataclasses import field
from typing import Any, Callable, Mapping, Optional, Sequence

import jax
import numpy as np
from jax.sharding import AbstractMesh, AxisType, Mesh, NamedSharding, PartitionSpec

MESH_AXES = ("data", "fsdp", "tensor")

# Logical axis -> mesh axes. Parameters: embed (model width) is the FSDP axis, heads / mlp / vocab the tensor axis.
# Activations use batch / length / act_embed / act_vocab, and the parameter names heads / kv_heads / mlp.
DEFAULT_RULES: dict[str, tuple[str, ...]] = {
    "batch": ("data", "fsdp"),
    "length": (),
    "act_embed": (),
    # Logits whole along the vocabulary: the losses and the sampler pick target tokens out of them, a gather
    # that XLA cannot do on a vocabulary split without replicating it first.
    "act_vocab": (),
    "embed": ("fsdp",),
    "heads": ("tensor",),
    "kv_heads": ("tensor",),
    "mlp": ("tensor",),
    "vocab": ("tensor",),
    "lora_rank": (),
    "patch": (),
    "vision_embed": ("fsdp",),
    "vision_heads": ("tensor",),
    # The fused qkv output is reshaped to (3, heads, head_dim): a tensor split of the 3*d axis would not line up
    # with the heads, so it is only FSDP-sharded on its input.
    "vision_qkv": (),
    "vision_mlp": ("tensor",),
    "merger_in": ("fsdp",),
    "merger_hidden": ("tensor",),
}

# Linear layers: module path (regex, searched at the end of the parameter's module path) -> logical axes of the
# kernel (in, out). Bias = (out,), LoRA A = (in, lora_rank), LoRA B = (lora_rank, out).
LINEAR_AXES: tuple[tuple[str, tuple[str, str]], ...] = (
    (r"self_attn/q_proj", ("embed", "heads")),
    (r"self_attn/(k|v)_proj", ("embed", "kv_heads")),
    (r"self_attn/o_proj", ("heads", "embed")),
    (r"mlp/(gate|up)_proj", ("embed", "mlp")),
    (r"mlp/down_proj", ("mlp", "embed")),
    (r"lm_head", ("embed", "vocab")),
    (r"visual/patch_embed", ("patch", "vision_embed")),
    (r"attn/qkv", ("vision_embed", "vision_qkv")),
    (r"attn/proj", ("vision_heads", "vision_embed")),
    (r"mlp/fc1", ("vision_embed", "vision_mlp")),
    (r"mlp/fc2", ("vision_mlp", "vision_embed")),
    (r"merger/mlp_0", ("merger_in", "merger_hidden")),
    (r"merger/mlp_2", ("merger_hidden", "embed")),
)
# Other parameters: path regex (searched at the end of the parameter path) -> logical axes.
PARAM_AXES: tuple[tuple[str, tuple[str | None, ...]], ...] = (
    (r"embed_tokens/embedding", ("vocab", "embed")),
    (r"(norm|norm1|norm2|input_layernorm|post_attention_layernorm|ln_q)/(weight|bias)", (None,)),
)
_LINEAR_RES = tuple((re.compile(rf"(^|/){p}$"), axes) for p, axes in LINEAR_AXES)
_PARAM_RES = tuple((re.compile(rf"(^|/){p}$"), axes) for p, axes in PARAM_AXES)
_LINEAR_LEAVES = {"kernel": lambda i, o: (i, o), "bias": lambda i, o: (o,),
                  "lora/lora_a": lambda i, o: (i, "lora_rank"), "lora/lora_b": lambda i, o: ("lora_rank", o)}


@dataclasses.dataclass
class MeshConfig:
  """Mesh shape (-1 = all remaining devices; the product must equal the device count), multi-host start-up and
  the logical-axis rules. A plain (not frozen) dataclass: it is the Hydra schema of the `mesh` config group."""
  data: int = -1
  fsdp: int = 1
  tensor: int = 1
  distributed: Optional[bool] = None   # jax.distributed.initialize: None = when the environment says multi-host
  rules: dict[str, list[str]] = field(default_factory=lambda: {k: list(v) for k, v in DEFAULT_RULES.items()})


def mesh_shape(cfg: MeshConfig, n_devices: int) -> tuple[int, int, int]:
  """(data, fsdp, tensor) with a -1 entry resolved to the remaining devices."""
  sizes = [cfg.data, cfg.fsdp, cfg.tensor]
  if sizes.count(-1) > 1 or any(s == 0 or s < -1 for s in sizes):
    raise ValueError(f"mesh (data={cfg.data}, fsdp={cfg.fsdp}, tensor={cfg.tensor}): sizes must be >= 1, with at "
                     f"most one -1 (= the remaining devices)")
  known = math.prod(s for s in sizes if s != -1)
  if -1 in sizes:
    if n_devices % known:
      raise ValueError(f"mesh (data={cfg.data}, fsdp={cfg.fsdp}, tensor={cfg.tensor}): {n_devices} devices are "
                       f"not divisible by {known}")
    sizes[sizes.index(-1)] = n_devices // known
  if math.prod(sizes) != n_devices:
    raise ValueError(f"mesh (data={sizes[0]}, fsdp={sizes[1]}, tensor={sizes[2]}) needs {math.prod(sizes)} devices, "
                     f"{n_devices} are available")
  return tuple(sizes)


def make_mesh(cfg: MeshConfig | None = None, *, devices: Sequence[jax.Device] | None = None) -> Mesh:
  """The (data, fsdp, tensor) mesh over `devices` (default: every device of every process)."""
  cfg = cfg or MeshConfig()
  devices = list(jax.devices() if devices is None else devices)
  shape = mesh_shape(cfg, len(devices))
  return jax.make_mesh(shape, MESH_AXES, axis_types=(AxisType.Auto,) * len(MESH_AXES), devices=devices)


def param_logical_axes(path: str) -> tuple[str | None, ...] | None:
  """Logical axes of the parameter at `path` ('language_model/layers/0/self_attn/q_proj/kernel'; a trailing
  '/value' and any prefix, e.g. an optimizer state's 'mu/', are allowed), or None for a path that is no parameter
  of the table (optimizer counters, RNG state, unknown parameters)."""
  path = path.removesuffix("/value")
  for leaf, axes_of in _LINEAR_LEAVES.items():
    if path.endswith("/" + leaf):
      module = path[:-len(leaf) - 1]
      for pattern, (i, o) in _LINEAR_RES:
        if pattern.search(module):
          return axes_of(i, o)
  for pattern, axes in _PARAM_RES:
    if pattern.search(path):
      return axes
  return None


def batch_logical_axes(name: str, ndim: int) -> tuple[str | None, ...]:
  """Logical axes of a batch array from the project's shape-suffix names: the letter 'b' of the suffix marks the
  batch axis (`input_ids_bt` -> axis 0, `position_ids_3bt` -> axis 1); arrays whose suffix has no 'b' (image
  patches `pixel_values_np`, `image_pos_hw_n2`: stacked one image per row, or packed patches) shard axis 0."""
  if ndim == 0:
    return ()
  suffix = name.rsplit("_", 1)[-1] if "_" in name else ""
  axis = suffix.index("b") if len(suffix) == ndim and "b" in suffix else 0
  return tuple("batch" if d == axis else None for d in range(ndim))


def path_str(path) -> str:
  return jax.tree_util.keystr(tuple(path), simple=True, separator="/")


@dataclasses.dataclass(frozen=True)
class ShardingPlan:
  """A mesh plus logical-axis rules: computes the NamedSharding of every parameter, optimizer-state leaf, batch
  array and activation. Hashable, so it can key compile caches and be a static jit argument. `mesh` may be an
  `AbstractMesh` for spec computations without devices."""
  mesh: Mesh | AbstractMesh
  rules: tuple[tuple[str, tuple[str, ...]], ...]

  @classmethod
  def create(cls, mesh: Mesh | AbstractMesh, rules: Mapping[str, Sequence[str] | str | None] | None = None
             ) -> ShardingPlan:
    merged = dict(DEFAULT_RULES)
    for name, axes in (rules or {}).items():
      axes = () if axes is None else (axes,) if isinstance(axes, str) else tuple(axes)
      unknown = [a for a in axes if a not in mesh.axis_names]
      if unknown:
        raise ValueError(f"mesh.rules.{name}: mesh axes {unknown} do not exist; expected some of {mesh.axis_names}")
      merged[name] = axes
    return cls(mesh, tuple(sorted(merged.items())))

  @functools.cached_property
  def _rules(self) -> dict[str, tuple[str, ...]]:
    return dict(self.rules)

  @property
  def axis_sizes(self) -> dict[str, int]:
    return dict(self.mesh.shape)

  def spec(self, logical: Sequence[str | None], shape: Sequence[int]) -> PartitionSpec:
    """PartitionSpec of an array of `shape` with these logical axes (see the module docstring on divisibility)."""
    if len(logical) != len(shape):
      raise ValueError(f"logical axes {tuple(logical)} do not match an array of shape {tuple(shape)}")
    sizes, used, parts = self.axis_sizes, set(), []
    for name, dim in zip(logical, shape):
      if name is not None and name not in self._rules:
        raise KeyError(f"logical axis {name!r} has no rule; known: {sorted(self._rules)}")
      kept, size = [], 1
      for axis in (() if name is None else self._rules[name]):
        if axis in used or dim % (size * sizes[axis]):
          break
        kept.append(axis)
        size *= sizes[axis]
      used.update(kept)
      parts.append(None if not kept else kept[0] if len(kept) == 1 else tuple(kept))
    return PartitionSpec(*parts)

  def sharding(self, logical: Sequence[str | None], shape: Sequence[int]) -> NamedSharding:
    return NamedSharding(self.mesh, self.spec(logical, shape))

  @property
  def replicated(self) -> NamedSharding:
    return NamedSharding(self.mesh, PartitionSpec())

  def state_shardings(self, tree: Any) -> Any:
    """NamedShardings of a state pytree (nnx.State of parameters, an optax state over them, RNG streams):
    parameters by the path table, everything else (counters, keys, scalars) replicated."""
    def one(path, x):
      logical = param_logical_axes(path_str(path))
      if logical is None or len(logical) != np.ndim(x):
        return self.replicated
      return self.sharding(logical, np.shape(x))
    return jax.tree_util.tree_map_with_path(one, tree)

  def batch_shardings(self, batch: Mapping[str, Any]) -> dict[str, NamedSharding]:
    """NamedShardings of a batch dict of named arrays (`batch_logical_axes`)."""
    return {k: self.sharding(batch_logical_axes(k, np.ndim(v)), np.shape(v)) for k, v in batch.items()}

  def leading_shardings(self, tree: Any) -> Any:
    """NamedShardings splitting axis 0 of every leaf over the batch axes (vmapped env states, key arrays)."""
    return jax.tree.map(lambda x: self.sharding(("batch",) + (None,) * (np.ndim(x) - 1), np.shape(x))
                        if np.ndim(x) else self.replicated, tree)

  def put_state(self, tree: Any) -> Any:
    return put(tree, self.state_shardings(tree))

  def put_batch(self, batch: Mapping[str, Any]) -> dict[str, jax.Array]:
    return put(dict(batch), self.batch_shardings(batch))

  def put_leading(self, tree: Any) -> Any:
    return put(tree, self.leading_shardings(tree))


def plan_from_config(cfg: MeshConfig | None = None, *, devices: Sequence[jax.Device] | None = None) -> ShardingPlan:
  cfg = cfg or MeshConfig()
  return ShardingPlan.create(make_mesh(cfg, devices=devices), cfg.rules)


# --- placement ---------------------------------------------------------------------------------------------

def _put_one(x: Any, sharding: NamedSharding) -> jax.Array:
  if jax.process_count() == 1 or (isinstance(x, jax.Array) and not x.is_fully_addressable):
    return jax.device_put(x, sharding)
  # Several processes: build the global array from this host's full copy (each device takes its slice).
  host = np.asarray(x)
  return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


def put(tree: Any, shardings: Any) -> Any:
  """Places every leaf of `tree` with the matching NamedSharding (single- or multi-process)."""
  return jax.tree.map(_put_one, tree, shardings)


def put_batch(batch: Mapping[str, Any], plan: ShardingPlan | None) -> dict[str, jax.Array]:
  """A host batch as committed device arrays: split by rows over `plan`'s mesh, or on the default device."""
  # One device_put for the whole dict: the host-to-device copies are issued together, not one call each.
  return plan.put_batch(batch) if plan is not None else jax.device_put(dict(batch))


def to_host(x: Any) -> Any:
  """Host numpy copies of (possibly sharded, possibly multi-host) arrays."""
  if jax.process_count() == 1:
    return jax.device_get(x)
  from jax.experimental import multihost_utils
  return jax.tree.map(lambda a: np.asarray(multihost_utils.process_allgather(a, tiled=True))
                      if isinstance(a, jax.Array) and not a.is_fully_replicated else np.asarray(a), x)


# --- activations -------------------------------------------------------------------------------------------

_ACTIVE: contextvars.ContextVar[ShardingPlan | None] = contextvars.ContextVar("endovla_sharding_plan", default=None)


@contextlib.contextmanager
def activate(plan: ShardingPlan | None):
  """Makes `constrain` / `constrain_batch` / `constrain_leading` annotate with `plan` (None: no-ops)."""
  token = _ACTIVE.set(plan)
  try:
    yield plan
  finally:
    _ACTIVE.reset(token)


def active_plan() -> ShardingPlan | None:
  """The active plan when it has real devices (an AbstractMesh plan only computes specs), else None."""
  plan = _ACTIVE.get()
  return None if plan is None or isinstance(plan.mesh, AbstractMesh) else plan


def with_plan(fn: Callable, plan: ShardingPlan | None) -> Callable:
  """`fn` running under `activate(plan)` (for `jax.jit(with_plan(fn, plan))`: the plan applies at trace time)."""
  if plan is None:
    return fn

  @functools.wraps(fn)
  def wrapped(*args, **kwargs):
    with activate(plan):
      return fn(*args, **kwargs)
  return wrapped


def constrain(x: jax.Array, logical: Sequence[str | None]) -> jax.Array:
  """`with_sharding_constraint` of x to its logical axes under the active plan; x unchanged without one."""
  plan = active_plan()
  if plan is None:
    return x
  return jax.lax.with_sharding_constraint(x, plan.sharding(logical, x.shape))


def constrain_batch(batch: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
  """A batch dict of named arrays constrained to the batch shardings (identity without an active plan)."""
  plan = active_plan()
  if plan is None:
    return dict(batch)
  return jax.lax.with_sharding_constraint(dict(batch), plan.batch_shardings(batch))


def constrain_state(tree: Any) -> Any:
  """A parameter / optimizer-state pytree constrained to its rule shardings (identity without a plan)."""
  plan = active_plan()
  if plan is None:
    return tree
  return jax.lax.with_sharding_constraint(tree, plan.state_shardings(tree))


def constrain_leading(tree: Any) -> Any:
  """Every leaf constrained to split axis 0 over the batch axes (identity without an active plan)."""
  plan = active_plan()
  if plan is None:
    return tree
  return jax.lax.with_sharding_constraint(tree, plan.leading_shardings(tree))


# --- multi-host start-up -----------------------------------------------------------------------------------

def _launcher_processes() -> int:
  """Process count announced by JAX's variables or a launcher that jax.distributed detects (SLURM, Open MPI)."""
  for var in ("JAX_NUM_PROCESSES", "SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE"):
    if os.environ.get(var):
      return int(os.environ[var])
  return 1


def is_primary() -> bool:
  """Whether this process writes run-directory files: the first one (every process computes the same results,
  so the others would only write the same rows again, interleaved, into a shared directory)."""
  return jax.process_index() == 0


def initialize_distributed(enabled: bool | None = None) -> bool:
  """Calls `jax.distributed.initialize()` before any other JAX use, when `enabled` (True) or, for None, when the
  environment describes several processes: JAX_COORDINATOR_ADDRESS (+ JAX_NUM_PROCESSES, JAX_PROCESS_ID), or a
  SLURM / Open MPI launch of more than one task (jax detects those itself). Returns whether it initialised."""
  if enabled is False:
    return False
  if enabled is None and not (_launcher_processes() > 1 or os.environ.get("JAX_COORDINATOR_ADDRESS")):
    return False
  kwargs = {}
  if os.environ.get("JAX_COORDINATOR_ADDRESS"):
    kwargs["coordinator_address"] = os.environ["JAX_COORDINATOR_ADDRESS"]
    if os.environ.get("JAX_NUM_PROCESSES"):
      kwargs["num_processes"] = int(os.environ["JAX_NUM_PROCESSES"])
    if os.environ.get("JAX_PROCESS_ID"):
      kwargs["process_id"] = int(os.environ["JAX_PROCESS_ID"])
  jax.distributed.initialize(**kwargs)
  return True
