"""chronodreamer-jax: a purely functional JAX/Flax reimplementation of ChronoDreamer.

Stages (one module or subpackage each): ``splat`` (contact splats), ``sim`` (MJX scenes),
``data`` (DreamerBench layout), ``tokenizer`` (FSQ image tokenizer), ``model`` (world model),
``planner`` (online planning with a collision judge).
"""

import os as _os
import sys as _sys

__version__ = "0.1.0"

# MJX kinematics on the XLA CPU backend slows down exponentially with the depth of a kinematic
# chain unless the fusion emitters are off (measured: 194 ms -> 1.4 ms per call on a 5-link chain).
# The flag only takes effect if set before jax initialises its backend, so set it on import of the
# package when jax has not been imported yet; an explicit user setting is kept.
# XLA aborts the process on a flag it does not know, and newer jaxlib releases (0.11 on the GPU
# machines) no longer have this one: set it only for the jaxlib line it was measured on.
_CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"
_FLAG_JAXLIB_PREFIXES = ("0.10.",)


def _jaxlib_version() -> str:
    try:
        from importlib.metadata import version

        return version("jaxlib")
    except Exception:  # noqa: BLE001 - not installed or no metadata: leave XLA_FLAGS alone
        return ""


if (
    "jax" not in _sys.modules
    and "xla_cpu_use_fusion_emitters" not in _os.environ.get("XLA_FLAGS", "")
    and _jaxlib_version().startswith(_FLAG_JAXLIB_PREFIXES)
):
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + " " + _CPU_FLAG).strip()


def on_cuda_gpu() -> bool:
    """Whether jax's default back end is an NVIDIA (CUDA) GPU: the Pallas/Triton kernels' defaults
    (the splat renderer's, the world model's cached temporal attention) were measured there only.
    False where that cannot be told."""
    import jax

    if jax.default_backend() != "gpu":
        return False
    try:
        return "cuda" in jax.devices()[0].client.platform_version.lower()
    except (AttributeError, IndexError, RuntimeError):
        return False


def cpu_fusion_compiler_options() -> dict:
    """``jax.jit`` compiler options that turn XLA's CPU fusion emitters back on for one function,
    where the flag above turned them off for the whole process; ``{}`` where it is not set (a
    jaxlib line without the flag, or XLA_FLAGS chosen otherwise), so nothing changes there.

    For top-level jits without MJX that the emitters make faster on the CPU and leave the same to
    float rounding: the world model's train step (a median 1.07x on the 2-core CPU;
    docs/benchmarks.md).
    Not for a function that other jits call: JAX refuses compiler options on a nested jit. The
    option is a field of XLA's DebugOptions, which every backend of a jaxlib that knows the flag
    accepts; only the CPU compiler reads it."""
    if _CPU_FLAG in _os.environ.get("XLA_FLAGS", "").split():
        return {"xla_cpu_use_fusion_emitters": True}
    return {}
