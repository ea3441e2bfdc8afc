"""Test configuration: CPU only, the MJX CPU flag set before jax is imported."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Headless OpenGL for mujoco.Renderer; must be set before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")
if "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false").strip()
