"""RGB rendering of recorded episodes with ``mujoco.Renderer`` (headless: EGL, else OSMesa).

The GL backend is chosen when ``mujoco`` is first imported, from ``MUJOCO_GL``; the ``sim``
package sets it (if unset, and only if mujoco is not imported yet) to ``egl`` when libEGL is
found, else ``osmesa`` when libOSMesa is. The scenes turn shadows and reflections off
(``<quality shadowsize="0" offsamples="0"/>``, reflectance 0), which makes CPU (Mesa llvmpipe)
rendering 20-70x faster than MuJoCo's defaults.
"""

from __future__ import annotations

import numpy as np
import mujoco


class RenderUnavailable(RuntimeError):
    """No headless GL context could be created (set MUJOCO_GL=egl or osmesa; see docs/sim.md)."""


class EpisodeRenderer:
    """Renders the ego and side cameras of a scene for recorded ``qpos`` sequences.

    Use as a context manager (or call :meth:`close`): GL contexts are released explicitly.
    """

    def __init__(self, mj_model: mujoco.MjModel, size: int, cameras=("ego", "side")):
        self.model = mj_model
        self.data = mujoco.MjData(mj_model)
        self.cameras = tuple(cameras)
        try:
            self.renderer = mujoco.Renderer(mj_model, size, size)
        except Exception as exc:  # GL / EGL / OSMesa errors come in several types
            raise RenderUnavailable(
                f"mujoco.Renderer could not start (MUJOCO_GL={__import__('os').environ.get('MUJOCO_GL')!r}): {exc}. "
                "Install Mesa's EGL (libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1) or OSMesa (libosmesa6) "
                "and set MUJOCO_GL=egl or osmesa before importing mujoco."
            ) from exc

    def render(self, qpos: np.ndarray) -> dict:
        """``qpos`` ``(T, nq)`` -> ``{camera: (T, H, W, 3) uint8}``."""
        qpos = np.asarray(qpos, np.float64)
        T = qpos.shape[0]
        h, w = self.renderer.height, self.renderer.width
        out = {c: np.zeros((T, h, w, 3), np.uint8) for c in self.cameras}
        for t in range(T):
            self.data.qpos[:] = qpos[t]
            mujoco.mj_kinematics(self.model, self.data)
            mujoco.mj_camlight(self.model, self.data)
            for c in self.cameras:
                self.renderer.update_scene(self.data, camera=c)
                out[c][t] = self.renderer.render()
        return out

    def close(self):
        if getattr(self, "renderer", None) is not None:
            self.renderer.close()
            self.renderer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
