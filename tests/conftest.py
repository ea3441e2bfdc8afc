"""Test configuration: CPU only; headless GL; the MJX CPU flag (set by the package import when
its jaxlib knows it), the XLA backend optimization level and the persistent compilation cache,
all before jax is imported."""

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

# The suite's XLA programs are kept on disk between runs (jax's persistent compilation cache; the
# key covers the program, XLA_FLAGS, the compile options and the jax version, so an edit only
# recompiles what it changed): on the 2-core CPU a second `make test` took 4 min 6 s, against
# 6 min 14 s for a first one (the two workers share programs) and 7 min 0 s without the cache.
# Capped at 1 GiB, least recently used entries evicted first (jax's LRU cache, which also locks
# the directory between the two xdist workers: hence filelock in the dev extra). Only programs
# that took 0.5 s or more to compile are kept. Set JAX_COMPILATION_CACHE_DIR= (empty) to run
# cold, or delete .jax_cache/.
try:
    import filelock  # noqa: F401 - jax's capped cache refuses to start without it
except ImportError:  # not installed with the dev extra: run cold rather than fail at the first compile
    pass
else:
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                          os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".jax_cache", "tests"))
    os.environ.setdefault("JAX_COMPILATION_CACHE_MAX_SIZE", str(1 << 30))
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

import chronodreamer_jax  # noqa: E402,F401  (sets XLA_FLAGS before jax starts)
