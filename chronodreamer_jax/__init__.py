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
_CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"
if "jax" not in _sys.modules and "xla_cpu_use_fusion_emitters" not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + " " + _CPU_FLAG).strip()
