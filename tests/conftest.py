"""Test configuration: CPU only; headless GL; the MJX CPU flag (set by the package import when
its jaxlib knows it) and the XLA backend optimization level before jax is imported."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Headless OpenGL for mujoco.Renderer; must be set before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")
# LLVM optimization level 0 for every XLA CPU compile of the test session (the xdist workers and
# the tests' subprocesses inherit it through the environment): the suite's time is almost all
# LLVM code generation of small programs that then run a few steps, e.g. the tiny world model's
# train step compiles in ~2.4 s instead of ~20 s. Only the LLVM backend's optimization changes;
# XLA's HLO passes (fusion, simplification) still run, so every check sees the same computation.
# The simulation's jits already compile at this level (SimConfig.compile_opt_level=0). An explicit
# level in XLA_FLAGS is kept (set one to test at XLA's default: --xla_backend_optimization_level=3).
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

import chronodreamer_jax  # noqa: E402,F401  (sets XLA_FLAGS before jax starts)
