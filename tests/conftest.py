"""Test configuration: CPU only; headless GL; the MJX CPU flag (set by the package import when
its jaxlib knows it) before jax is imported."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Headless OpenGL for mujoco.Renderer; must be set before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")

import chronodreamer_jax  # noqa: E402,F401  (sets XLA_FLAGS before jax starts)
