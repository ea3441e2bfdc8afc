"""Damped-least-squares inverse kinematics of the arm's tool tip, in JAX (MJX).

Runs on the arm-only model (:func:`chronodreamer_jax.sim.scenes.arm_only_xml`, the same kinematic
chain as in every scene, so it does not pay for the objects' bodies): per iteration
``mjx.kinematics`` -> ``mjx.com_pos`` -> ``mjx.jac`` at the tip site, then

``dq = J^T (J J^T + lambda^2 I)^{-1} e + k (I - J^+ J)(q_rest - q)``, ``q <- clip(q + dq, range)``

with ``e`` the tip position error and ``J^+ = J^T (J J^T + lambda^2 I)^{-1}``; the second term
(gain ``k``) pulls the one redundant degree of freedom toward the rest pose. ``lax.scan`` over
the iterations; vmappable over targets and initial guesses.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from chronodreamer_jax.sim import scenes


@functools.lru_cache(maxsize=None)
def arm_model():
    """``(mj_model, mjx_model, tip_site_id, tip_body_id)`` of the arm alone (cached)."""
    mj_model = mujoco.MjModel.from_xml_string(scenes.arm_only_xml())
    site = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, "tip")
    with jax.ensure_compile_time_eval():  # may first be called while tracing: keep arrays concrete
        m = mjx.put_model(mj_model)
    return mj_model, m, site, int(mj_model.site_bodyid[site])


def tip_position(m: mjx.Model, q: jax.Array, site: int) -> jax.Array:
    """Forward kinematics of the tip site for joint angles ``q`` (4,)."""
    d = mjx.make_data(m).replace(qpos=q)
    d = mjx.kinematics(m, d)
    return d.site_xpos[site]


def solve_ik(target: jax.Array, q_init: jax.Array, iterations: int = 30, damping: float = 0.05,
             nullspace_gain: float = 0.05) -> tuple[jax.Array, jax.Array]:
    """Joint angles (4,) whose tip reaches ``target`` (3,), from ``q_init`` (4,).

    Returns ``(q, error)`` with ``error`` the remaining tip distance (m). Jit-/vmap-able
    (``iterations`` must be static).
    """
    mj_model, m, site, body = arm_model()
    lo = jnp.asarray(mj_model.jnt_range[:, 0], jnp.float32)
    hi = jnp.asarray(mj_model.jnt_range[:, 1], jnp.float32)
    q_rest = jnp.asarray(scenes.Q_REST, jnp.float32)
    d0 = mjx.make_data(m)
    eye3 = jnp.eye(3, dtype=jnp.float32)
    eye4 = jnp.eye(4, dtype=jnp.float32)

    def body_fn(q, _):
        d = mjx.kinematics(m, d0.replace(qpos=q))
        d = mjx.com_pos(m, d)
        tip = d.site_xpos[site]
        jacp, _ = mjx.jac(m, d, tip, body)  # (nv, 3)
        j = jacp.T  # (3, 4)
        e = target - tip
        pinv = j.T @ jnp.linalg.solve(j @ j.T + damping**2 * eye3, eye3)  # (4, 3)
        dq = pinv @ e + nullspace_gain * (eye4 - pinv @ j) @ (q_rest - q)
        return jnp.clip(q + dq, lo, hi), None

    q, _ = jax.lax.scan(body_fn, jnp.asarray(q_init, jnp.float32), None, length=iterations)
    err = jnp.linalg.norm(tip_position(m, q, site) - target)
    return q, err
