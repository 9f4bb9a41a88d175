"""XLA flags that must be in the environment before JAX starts a backend (import this before any computation).

MJX kinematics compile pathologically slowly on CPU with XLA's fusion emitters (google-deepmind/mujoco#2957,
DESIGN.md). jaxlib 0.10 has a switch for them; XLA aborts the process on flags it does not know, and the switch is
gone from jaxlib 0.11 (and absent from the CUDA builds we have seen), so it is set only where it exists.
"""

from __future__ import annotations

import os
from importlib import metadata

CPU_FUSION_FLAG = "--xla_cpu_use_fusion_emitters=false"


def _version(dist: str) -> tuple[int, ...] | None:
  try:
    return tuple(int(p) for p in metadata.version(dist).split(".")[:2])
  except (metadata.PackageNotFoundError, ValueError):
    return None


def _has_cuda_plugin() -> bool:
  return any((d.metadata["Name"] or "").lower().startswith(("jax-cuda", "jax_cuda"))
             for d in metadata.distributions())


def cpu_fusion_flag_supported() -> bool:
  version = _version("jaxlib")
  return version is not None and version < (0, 11) and not _has_cuda_plugin()


def set_mjx_cpu_flags() -> None:
  """Adds the CPU fusion-emitter switch to XLA_FLAGS where this jaxlib has it (keeps the user's other flags)."""
  if not cpu_fusion_flag_supported():
    return
  flags = os.environ.get("XLA_FLAGS", "")
  if "xla_cpu_use_fusion_emitters" not in flags:
    os.environ["XLA_FLAGS"] = f"{flags} {CPU_FUSION_FLAG}".strip()
