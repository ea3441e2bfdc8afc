"""OU joystick: statistics of the raw process, post-processing and workspace clipping."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from chronodreamer_jax.sim import joystick as js


def _params(theta=1.5, sigma=1.2, dt=0.05, min_norm=0.3, eps=0.1, v_scale=0.25,
            lo=(-1.0, -1.0, -1.0), hi=(1.0, 1.0, 1.0), mu=(0.0, 0.0, 0.0)):
    return js.OUParams(theta, jnp.asarray(mu, jnp.float32), sigma, dt, min_norm, eps, v_scale,
                       jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32))


def _chains(params, n_chains=4000, n_steps=600, seed=0):
    """Raw OU states (n_steps, n_chains, 3) through the full joystick step (post-processing aside)."""
    x0 = jnp.zeros((n_chains, 3), jnp.float32)
    p0 = jnp.zeros((n_chains, 3), jnp.float32)
    step = jax.vmap(js.joystick_step, in_axes=(0, 0, 0, None))

    def body(carry, key):
        x, p = carry
        x, _, p = step(jax.random.split(key, n_chains), x, p, params)
        return (x, p), x

    keys = jax.random.split(jax.random.key(seed), n_steps)
    _, xs = jax.jit(lambda k: jax.lax.scan(body, (x0, p0), k))(keys)
    return np.asarray(xs)


def test_ou_stationary_variance_and_autocorrelation():
    params = _params(theta=1.5, sigma=1.2, dt=0.05)
    xs = _chains(params)[200:]  # burn-in: 200 * theta * dt = 15 correlation times
    var = xs.var(axis=(0, 1))
    expected = js.stationary_variance(params)  # sigma^2 / (theta (2 - theta dt))
    np.testing.assert_allclose(var, expected, rtol=0.04)
    # Continuous-time limit sigma^2 / (2 theta) to within the discretization's theta dt / 2.
    np.testing.assert_allclose(var, 1.2**2 / (2 * 1.5), rtol=0.08)
    centred = xs - xs.mean(axis=(0, 1))
    for k in (1, 2, 5, 10, 20):
        rho = (centred[k:] * centred[:-k]).mean(axis=(0, 1)) / var
        np.testing.assert_allclose(rho, np.exp(-1.5 * 0.05 * k), atol=0.03)


def test_ou_mean_reverts_to_mu():
    params = _params(mu=(0.5, -0.25, 0.0), sigma=0.5)
    xs = _chains(params, n_chains=2000, n_steps=300)[150:]
    np.testing.assert_allclose(xs.mean(axis=(0, 1)), [0.5, -0.25, 0.0], atol=0.03)


def test_min_norm_rescale_keeps_direction_and_handles_zero():
    key = jax.random.key(1)
    x = jnp.array([0.03, -0.04, 0.0])  # norm 0.05 < 0.3
    y = js.min_norm_rescale(key, x, 0.3)
    assert np.isclose(np.linalg.norm(y), 0.3, atol=1e-6)
    np.testing.assert_allclose(np.asarray(y) / 0.3, np.asarray(x) / 0.05, atol=1e-6)
    big = jnp.array([1.0, 2.0, -0.5])
    np.testing.assert_array_equal(js.min_norm_rescale(key, big, 0.3), big)
    zeros = [np.asarray(js.min_norm_rescale(k, jnp.zeros(3), 0.3)) for k in jax.random.split(key, 8)]
    for z in zeros:
        assert np.isclose(np.linalg.norm(z), 0.3, atol=1e-6)
    assert len({tuple(np.round(z, 5)) for z in zeros}) == 8  # random unit directions


def test_deadzone_per_component():
    out = js.deadzone(jnp.array([0.05, -0.09, 0.1, -0.5]), 0.1)
    np.testing.assert_array_equal(out, np.float32([0.0, 0.0, 0.1, -0.5]))


def test_command_is_rescale_then_deadzone():
    params = _params(min_norm=0.3, eps=0.1)
    key = jax.random.key(3)
    cmd = js.joystick_command(key, jnp.array([0.02, 0.001, 0.0]), params)
    # Rescaled to (0.29985, 0.015, 0): the small second component then falls in the deadzone.
    np.testing.assert_allclose(cmd, [0.3 * 0.02 / np.hypot(0.02, 0.001), 0.0, 0.0], rtol=1e-5)


def test_target_update_and_workspace_clipping():
    params = _params(sigma=5.0, v_scale=2.0, lo=(0.2, -0.1, 0.0), hi=(0.5, 0.1, 0.2))
    p = jnp.array([0.3, 0.0, 0.1])
    np.testing.assert_allclose(js.update_target(p, jnp.array([1.0, 0.0, -1.0]), params),
                               [0.3 + 2.0 * 0.05, 0.0, 0.1 - 2.0 * 0.05], atol=1e-7)
    np.testing.assert_allclose(js.update_target(p, jnp.array([10.0, -10.0, 10.0]), params), [0.5, -0.1, 0.2])
    step = jax.jit(js.joystick_step)
    x = jnp.zeros(3)
    ps = []
    for key in jax.random.split(jax.random.key(0), 300):
        x, _, p = step(key, x, p, params)
        ps.append(np.asarray(p))
    ps = np.stack(ps)
    assert (ps >= np.array([0.2, -0.1, 0.0]) - 1e-7).all() and (ps <= np.array([0.5, 0.1, 0.2]) + 1e-7).all()
    assert (np.isclose(ps, [0.2, -0.1, 0.0]) | np.isclose(ps, [0.5, 0.1, 0.2])).any()  # it does hit walls


def test_joystick_step_is_pure_and_keyed():
    params = _params()
    step = jax.jit(js.joystick_step)
    a = step(jax.random.key(5), jnp.ones(3), jnp.zeros(3), params)
    b = step(jax.random.key(5), jnp.ones(3), jnp.zeros(3), params)
    c = step(jax.random.key(6), jnp.ones(3), jnp.zeros(3), params)
    for u, v in zip(a, b):
        np.testing.assert_array_equal(u, v)
    assert not np.allclose(a[0], c[0])
