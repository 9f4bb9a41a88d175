"""Test-session settings shared by every test file."""

import os
import shutil

# MJX kinematics compile pathologically slowly on CPU with XLA's fusion emitters (google-deepmind/mujoco#2957);
# must be set before jax is imported. GPU builds of XLA reject the flag, so only where there is no GPU.
if shutil.which("nvidia-smi") is None:
  os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")
  os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", False)
# Reuse compiled executables across test runs on the same machine.
jax.config.update("jax_compilation_cache_dir", os.path.join(os.path.expanduser("~"), ".cache", "endovla_jax_xla"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
