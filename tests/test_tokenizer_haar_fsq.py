"""Haar transform and FSQ: exact inverses, straight-through gradient, index factorization."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from chronodreamer_jax.tokenizer import fsq
from chronodreamer_jax.tokenizer.haar import haar2d, inverse_haar2d

LEVELS = fsq.PAPER_LEVELS


def test_haar_round_trip_and_shapes():
    x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 16, 8, 3)), jnp.float32)
    y = haar2d(x, levels=2)
    assert y.shape == (2, 4, 2, 48)
    np.testing.assert_allclose(np.asarray(inverse_haar2d(y, levels=2)), np.asarray(x), atol=1e-6)
    np.testing.assert_allclose(np.asarray(inverse_haar2d(haar2d(x, 1), 1)), np.asarray(x), atol=1e-6)


def test_haar_known_values():
    # One 2x2 block [[a, b], [c, d]] -> LL, LH, HL, HH.
    x = jnp.array([[1.0, 2.0], [3.0, 4.0]]).reshape(1, 2, 2, 1)
    np.testing.assert_allclose(np.asarray(haar2d(x, 1)).ravel(), [2.5, -0.5, -1.0, 0.0])
    # A constant image keeps its value in the LL band of both levels, all detail bands are 0.
    const = jnp.full((1, 8, 8, 2), 0.7)
    y = np.asarray(haar2d(const, 2))
    np.testing.assert_allclose(y[..., :2], 0.7, atol=1e-6)
    np.testing.assert_allclose(y[..., 2:], 0.0, atol=1e-6)


def test_haar_rejects_bad_shapes():
    with pytest.raises(ValueError, match="divisible by 4"):
        haar2d(jnp.zeros((1, 6, 8, 3)), 2)
    with pytest.raises(ValueError, match="divisible by 16"):
        inverse_haar2d(jnp.zeros((1, 2, 2, 12)), 2)
    with pytest.raises(ValueError, match=r"\(B, H, W, C\)"):
        haar2d(jnp.zeros((8, 8, 3)), 2)


def test_fsq_round_trip_over_all_codes():
    assert fsq.codebook_size(LEVELS) == 64_000
    idx = jnp.arange(64_000, dtype=jnp.int32)
    codes = fsq.indices_to_codes(idx, LEVELS)
    assert codes.shape == (64_000, 6) and codes.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(fsq.codes_to_indices(codes, LEVELS)), np.arange(64_000))
    # Every code is distinct, on its channel's grid in [-1, 1], and quantize leaves it unchanged.
    assert len(np.unique(np.asarray(codes), axis=0)) == 64_000
    assert float(codes.min()) == -1.0 and float(codes.max()) <= 1.0
    grids = [set(np.unique(np.asarray(codes[:, i])).tolist()) for i in range(6)]
    assert grids[0] == {-1.0, -0.75, -0.5, -0.25, 0.0, 0.25, 0.5, 0.75}
    assert grids[5] == {-1.0, -0.5, 0.0, 0.5, 1.0}
    # The digits are the mixed radix of the index, and the codes an affine map of them.
    digits = np.asarray(fsq.indices_to_digits(idx, LEVELS))
    assert digits.dtype == np.int32 and (digits >= 0).all() and (digits < np.array(LEVELS)).all()
    np.testing.assert_array_equal(digits @ np.concatenate([[1], np.cumprod(LEVELS[:-1])]), np.arange(64_000))
    np.testing.assert_array_equal(np.asarray(codes), (digits - np.array(LEVELS) // 2) / (np.array(LEVELS) // 2))


def test_quantize_values_lie_on_the_grid_and_reach_every_level():
    z = jnp.linspace(-6, 6, 2001)[:, None] * jnp.ones((1, 6))
    q = np.asarray(fsq.quantize(z, LEVELS))
    for i, n in enumerate(LEVELS):
        values = np.unique(q[:, i])
        assert len(values) == n
        np.testing.assert_allclose(values * (n // 2), np.round(values * (n // 2)))
    assert np.all(np.asarray(fsq.quantize(jnp.zeros((1, 6)), LEVELS)) == 0.0)
    idx = fsq.codes_to_indices(fsq.quantize(z, LEVELS), LEVELS)
    assert idx.dtype == jnp.int32 and int(idx.min()) >= 0 and int(idx.max()) < 64_000


def test_straight_through_gradient_is_identity():
    x = jnp.linspace(-3.3, 3.3, 17)
    assert np.all(np.asarray(fsq.round_ste(x)) == np.round(np.asarray(x)))
    np.testing.assert_allclose(np.asarray(jax.grad(lambda v: jnp.sum(fsq.round_ste(v) * 3.0))(x)), 3.0)
    # Through quantize the gradient is exactly the gradient of the (smooth) bounding.
    z = jnp.asarray(np.random.default_rng(1).normal(size=(5, 6)), jnp.float32)
    half = np.array([n // 2 for n in LEVELS], np.float32)
    g_q = jax.grad(lambda v: jnp.sum(fsq.quantize(v, LEVELS)))(z)
    g_b = jax.grad(lambda v: jnp.sum(fsq.bound(v, LEVELS) / half))(z)
    np.testing.assert_allclose(np.asarray(g_q), np.asarray(g_b), rtol=1e-6)
    assert np.all(np.asarray(g_q) > 0)


def test_index_factorization():
    idx = jnp.arange(64_000, dtype=jnp.int32)
    z0, z1 = fsq.split_index(idx)
    assert int(z0.max()) == 255 and int(z1.max()) == 249 and int(z0.min()) == 0
    np.testing.assert_array_equal(np.asarray(z1 * 256 + z0), np.arange(64_000))
    np.testing.assert_array_equal(np.asarray(fsq.merge_index(z0, z1)), np.arange(64_000))


def test_entropy_terms():
    # Latents spread over all levels: high batch entropy; all tokens at one point: batch entropy ~ 0.
    codes = fsq.indices_to_codes(jnp.arange(64_000), LEVELS)
    half = np.array([n // 2 for n in LEVELS], np.float32)
    # Invert the bounding to get latents that land on each code.
    levels = np.array(LEVELS, np.float32)
    half_l = (levels - 1) * (1 - 1e-3) / 2
    offset = np.where(levels % 2 == 0, 0.5, 0.0)
    # The outermost levels are reached only asymptotically (tanh): aim just inside them.
    ratio = np.clip((np.asarray(codes) * half + offset) / half_l, -0.99999, 0.99999)
    z = np.arctanh(ratio) - np.arctanh(offset / half_l)
    h_sample, h_batch = fsq.entropy_terms(jnp.asarray(z), LEVELS, temperature=0.01)
    assert float(h_sample) < 0.05
    np.testing.assert_allclose(float(h_batch), np.log(64_000), rtol=1e-3)
    _, h_batch_one = fsq.entropy_terms(jnp.zeros((100, 6)), LEVELS, temperature=0.01)
    assert float(h_batch_one) < 0.05
    loss = fsq.entropy_loss(jnp.asarray(z), LEVELS, temperature=0.01)
    assert float(loss) < -10.0
