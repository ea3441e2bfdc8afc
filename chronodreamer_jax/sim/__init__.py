"""MJX tabletop simulation of the four DreamerBench scenarios (see docs/sim.md).

Public API: :class:`SimConfig`, :data:`SCENARIOS`, :func:`record_episodes`, :func:`precompile`; building blocks in
``scenes`` (MJCF), ``joystick`` (OU excitation), ``ik`` (DLS IK), ``contacts`` (contact
extraction), ``episode`` (the recording step and batched scan), ``render`` (RGB).
"""

import ctypes.util as _ctypes_util
import os as _os
import sys as _sys

# mujoco picks its GL backend at import time: choose a headless one first if nobody did.
if "mujoco" not in _sys.modules and "MUJOCO_GL" not in _os.environ:
    if _ctypes_util.find_library("EGL"):
        _os.environ["MUJOCO_GL"] = "egl"
    elif _ctypes_util.find_library("OSMesa"):
        _os.environ["MUJOCO_GL"] = "osmesa"

from chronodreamer_jax.sim.config import SimConfig  # noqa: E402
from chronodreamer_jax.sim.episode import precompile  # noqa: E402
from chronodreamer_jax.sim.record import record_episodes  # noqa: E402
from chronodreamer_jax.sim.scenes import SCENARIOS  # noqa: E402

__all__ = ["SimConfig", "SCENARIOS", "precompile", "record_episodes"]
