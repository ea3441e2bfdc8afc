"""experiments.step_probe: features against a direct computation, and a probe that learns a rule."""
import jax
import numpy as np
import pytest

from experiments.step_probe import FEATURE_GROUPS, probe_counts, step_features, train_probe

LEVELS = (8, 8, 8, 5, 5, 5)
BASIS = np.concatenate([[1], np.cumprod(LEVELS[:-1])])


def _video(digits_FHWC):
    return (digits_FHWC * BASIS).sum(-1)


def test_features_and_steps_match_a_direct_computation():
    rng = np.random.default_rng(0)
    F, H, W = 6, 3, 4
    digits = rng.integers(0, np.array(LEVELS), (F, H, W, 6))
    seg = np.array([0, 0, 0, 0, 1, 1])  # triples (0,1,2), (1,2,3) only: none across the change
    actions, qdot = rng.normal(size=(F, 3)), rng.normal(size=(F, 4))
    x, steps, small = step_features(_video(digits), seg, actions, qdot, LEVELS)
    assert x.shape == (2 * H * W, 6 + 48 + 6 + 48 + 10 + 2) and steps.shape == (2 * H * W, 6)
    for i, t in enumerate((2, 3)):
        for y, xx in ((0, 0), (1, 2), (2, 3)):
            row = x[i * H * W + y * W + xx]
            own = digits[t - 1, y, xx].astype(float)
            np.testing.assert_allclose(row[:6], own / (np.array(LEVELS) - 1), rtol=1e-6)
            # first neighbour (-1, -1), edges repeated
            ny, nx = max(y - 1, 0), max(xx - 1, 0)
            np.testing.assert_allclose(row[6:12], digits[t - 1, ny, nx] - own)
            np.testing.assert_allclose(row[54:60], own - digits[t - 2, y, xx])
            np.testing.assert_allclose(row[108:111], actions[t - 1], rtol=1e-6)
            np.testing.assert_allclose(row[111:114], actions[t], rtol=1e-6)
            np.testing.assert_allclose(row[-2:], [y / H, xx / W], rtol=1e-6)
            step = digits[t, y, xx] - digits[t - 1, y, xx]
            np.testing.assert_array_equal(steps[i * H * W + y * W + xx], np.clip(step, -1, 1) + 1)
            assert small[i * H * W + y * W + xx] == (np.abs(step) <= 1).all()
    x_small, _, _ = step_features(_video(digits), seg, actions, qdot, LEVELS, drop=("nb", "nbh"))
    assert x_small.shape[1] == x.shape[1] - 96


def test_bad_inputs_raise():
    v = np.zeros((4, 2, 2), np.int64)
    with pytest.raises(ValueError, match="unknown feature groups"):
        step_features(v, np.zeros(4), np.zeros((4, 3)), np.zeros((4, 4)), LEVELS, drop=("colour",))
    with pytest.raises(ValueError, match="segment ids"):
        step_features(v, np.zeros(3), np.zeros((4, 3)), np.zeros((4, 4)), LEVELS)
    with pytest.raises(ValueError, match="token ids"):
        step_features(v + 64000, np.zeros(4), np.zeros((4, 3)), np.zeros((4, 4)), LEVELS)
    assert set(FEATURE_GROUPS) == {"own", "nb", "hist", "nbh", "glob", "pos"}


def _rule_stream(rng, F):
    """Channel 0 of every cell steps by sign(action[t, 0]) at t (the actions never push it out of its
    range); the other channels never move. Copy-last is right only where the action is 0."""
    actions = rng.normal(size=(F, 3)) * (rng.random((F, 1)) < 0.5)
    digits = np.zeros((F, 2, 2, 6), np.int64)
    digits[0, ..., 0] = 3
    for t in range(1, F):
        level = digits[t - 1, 0, 0, 0]
        if (level == 7 and actions[t, 0] > 0) or (level == 0 and actions[t, 0] < 0):
            actions[t, 0] = -actions[t, 0]
        digits[t] = digits[t - 1]
        digits[t, ..., 0] += int(np.sign(actions[t, 0]))
    return _video(digits), np.zeros(F), actions, np.zeros((F, 4))


def test_the_probe_learns_an_action_rule_copy_last_misses():
    rng = np.random.default_rng(1)
    train = step_features(*_rule_stream(rng, 600), LEVELS)
    held = step_features(*_rule_stream(rng, 200), LEVELS)
    params, norm = train_probe(jax.random.key(0), train[0], train[1], hidden=32, epochs=150, batch=256, lr=3e-3)
    counts = probe_counts(params, norm, *held, margins=(0.0, float("inf")))
    n = counts["tokens"]
    assert n == 198 * 4
    assert counts["copy_correct"] / n < 0.75
    assert counts["margins"]["0.0"]["correct"] / n > 0.95
    # A margin no probe clears is copy-last exactly.
    assert counts["margins"]["inf"]["correct"] == counts["copy_correct"]
    assert counts["margins"]["inf"]["deviations"] == 0
