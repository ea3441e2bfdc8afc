"""experiments.token_changes: level digits and change counts on hand-built token streams."""
import numpy as np
import pytest

from chronodreamer_jax.tokenizer import fsq
from experiments.token_changes import change_stats, level_digits, merge_stats, summary_lines

LEVELS = (8, 8, 8, 5, 5, 5)


def _index(digits):
    basis = np.concatenate([[1], np.cumprod(LEVELS[:-1])])
    return int(np.dot(digits, basis))


def test_level_digits_invert_the_mixed_radix_and_agree_with_fsq_codes():
    indices = np.arange(0, 64000, 7)
    digits = level_digits(indices, LEVELS)
    assert digits.shape == (len(indices), 6) and (digits >= 0).all() and (digits < np.array(LEVELS)).all()
    basis = np.concatenate([[1], np.cumprod(LEVELS[:-1])])
    np.testing.assert_array_equal(digits @ basis, indices)
    # Codes are an increasing affine map of the digits, channel by channel.
    codes = np.asarray(fsq.indices_to_codes(indices, LEVELS))
    for c in range(6):
        order = np.argsort(digits[:, c], kind="stable")
        assert np.all(np.diff(codes[order, c]) >= 0)
    with pytest.raises(ValueError, match="token ids"):
        level_digits([64000], LEVELS)


def test_change_stats_counts_steps_and_what_follows_them():
    a = [0, 0, 0, 0, 0, 0]
    up = [1, 0, 0, 0, 0, 0]
    two = [1, 0, 0, 2, 0, 0]
    # Position 0: a -> up -> up (a step, then stays); position 1: a -> up -> a (step back);
    # position 2: a -> a -> two (no step at t-1; two channels, L1 3 at t).
    frames = [[a, a, a], [up, up, a], [up, a, two]]
    video = np.array([[_index(d) for d in frame] for frame in frames])
    stats = change_stats(video, np.zeros(3, int), LEVELS)
    assert stats["tokens"] == 6 and stats["changed"] == 4
    assert stats["channels_changed"][1] == 3 and stats["channels_changed"][2] == 1
    assert stats["l1"] == {1: 3, 3: 1}
    assert stats["single_step"] == 2 and stats["then_stay"] == 1 and stats["then_back"] == 1
    assert stats["then_repeat"] == 0
    # A new episode at frame 2 leaves one pair and no triple.
    split = change_stats(video, np.array([0, 0, 1]), LEVELS)
    assert split["tokens"] == 3 and split["changed"] == 2 and split["single_step"] == 0
    merged = merge_stats([stats, split])
    assert merged["tokens"] == 9 and merged["channels_changed"][1] == 5
    assert any("stays 50.0%" in line for line in summary_lines(stats))


def test_change_stats_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="segment ids"):
        change_stats(np.zeros((4, 3), int), np.zeros(3, int), LEVELS)
