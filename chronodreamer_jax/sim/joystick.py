"""The paper's stochastic joystick: an Ornstein-Uhlenbeck process filtered into a target.

Per control step k (time step ``dt``):

1. Euler-Maruyama OU update of the latent state ``X`` (3,):
   ``X_{k+1} = X_k + theta (mu - X_k) dt + sigma sqrt(dt) xi_k``, ``xi_k ~ N(0, I_3)``.
2. Post-processing into the joystick command (a copy: the OU state itself is not modified, so
   ``X`` keeps the OU statistics: stationary variance ``sigma^2 / (theta (2 - theta dt))`` per
   component, ``~ sigma^2 / (2 theta)``, and lag-k autocorrelation ``(1 - theta dt)^k ~
   exp(-theta dt k)``):
   a. minimum magnitude: ``m = |X|``; if ``0 < m < m_min``: ``X <- (m_min / m) X``; if ``m == 0``:
      ``X <- v m_min`` with ``v`` a random unit vector;
   b. per-component deadzone: ``X_i <- 0`` where ``|X_i| < eps``.
3. Target update ``p <- clip_P(p + v_scale X dt)``, component-wise clipping to the workspace box.

All functions are pure and jit-/vmap-able; randomness only through explicit keys.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class OUParams(NamedTuple):
    """OU and joystick parameters (arrays or floats; a pytree so they may be traced)."""

    theta: float
    mu: jax.Array  # (3,)
    sigma: float
    dt: float
    min_norm: float
    deadzone: float
    v_scale: float
    lo: jax.Array  # (3,) workspace box
    hi: jax.Array  # (3,)


def ou_update(key: jax.Array, x: jax.Array, params: OUParams) -> jax.Array:
    """One Euler-Maruyama step of the OU SDE: ``(..., 3) -> (..., 3)``."""
    xi = jax.random.normal(key, x.shape, x.dtype)
    return x + params.theta * (params.mu - x) * params.dt + params.sigma * jnp.sqrt(params.dt) * xi


def min_norm_rescale(key: jax.Array, x: jax.Array, min_norm: float) -> jax.Array:
    """Rescales ``x`` (3,) to norm ``min_norm`` if shorter; a random direction if exactly zero."""
    m = jnp.linalg.norm(x)
    v = jax.random.normal(key, x.shape, x.dtype)
    v = v / jnp.maximum(jnp.linalg.norm(v), 1e-12)
    scaled = x * (min_norm / jnp.where(m > 0, m, 1.0))
    return jnp.where(m == 0, v * min_norm, jnp.where(m < min_norm, scaled, x))


def deadzone(x: jax.Array, eps: float) -> jax.Array:
    """Zeroes the components with ``|x_i| < eps``."""
    return jnp.where(jnp.abs(x) < eps, 0.0, x)


def joystick_command(key: jax.Array, x: jax.Array, params: OUParams) -> jax.Array:
    """The post-processed command (3,) from the OU state ``x`` (rescale, then deadzone)."""
    return deadzone(min_norm_rescale(key, x, params.min_norm), params.deadzone)


def update_target(p: jax.Array, command: jax.Array, params: OUParams) -> jax.Array:
    """``clip_P(p + v_scale * command * dt)``."""
    return jnp.clip(p + params.v_scale * command * params.dt, params.lo, params.hi)


def joystick_step(key: jax.Array, x: jax.Array, p: jax.Array, params: OUParams):
    """One control step: returns ``(x_next, command, p_next)``.

    ``x_next`` is the raw OU state after the update, ``command`` the post-processed joystick
    command (the recorded action) and ``p_next`` the new end-effector target.
    """
    k_noise, k_dir = jax.random.split(key)
    x_next = ou_update(k_noise, x, params)
    command = joystick_command(k_dir, x_next, params)
    return x_next, command, update_target(p, command, params)


def stationary_variance(params: OUParams) -> float:
    """Per-component stationary variance of the discretized OU: ``sigma^2 dt / (1 - (1 - theta dt)^2)``."""
    a = 1.0 - params.theta * params.dt
    return params.sigma**2 * params.dt / (1.0 - a * a)
