"""experiments.token_changes: level digits and change counts on hand-built token streams."""
import numpy as np
import pytest

from chronodreamer_jax.data.windows import triples_within_segments
from chronodreamer_jax.tokenizer import fsq
from experiments.token_changes import (change_stats, level_digits, merge_stats, summary_lines, token_triples,
                                      transition_accuracy, transition_table)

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


def test_lookup_table_learns_a_deterministic_cycle_and_falls_back_to_copy():
    # Each position cycles 5 -> 9 -> 7 -> 5 ...: copying is always wrong, the pair (t-2, t-1)
    # names t exactly.
    cycle = np.array([5, 9, 7])
    video = np.stack([np.roll(cycle, -p)[np.arange(12) % 3] for p in range(4)], axis=1)  # (12, 4)
    seg = np.zeros(12, int)
    keys, prev, nxt = token_triples(video, seg)
    assert len(keys) == 10 * 4 and np.array_equal(prev, video[1:-1].ravel()) and np.array_equal(nxt, video[2:].ravel())
    table = transition_table(keys, prev, nxt)
    assert len(table["keys"]) == 3 and np.all(table["total"] == table["best_count"]) and np.all(table["copy_count"] == 0)
    acc = transition_accuracy(table, keys, prev, nxt, min_count=2)
    assert acc["copy_correct"] == 0 and acc["table_correct"] == acc["tokens"] == acc["deviations_right"] == 40
    # Keys seen fewer than min_count times, and keys never seen, fall back to the copy.
    assert transition_accuracy(table, keys, prev, nxt, min_count=100)["deviations"] == 0
    held = np.array([[1], [2], [3]])
    unseen = transition_accuracy(table, *token_triples(held, np.zeros(3, int)))
    assert unseen["deviations"] == 0 and unseen["tokens"] == 1
    # The position in the key: the same pair at another position is another key.
    pos_keys, _, _ = token_triples(video, seg, positional=True)
    assert len(np.unique(pos_keys)) == 12


def test_lookup_table_breaks_ties_towards_the_copy_and_respects_segments():
    # After (1, 2): next is 2 (the copy) twice and 3 twice: a tie, which goes to the copy;
    # after (4, 4): 6 three times against the copy once: the table predicts 6.
    keys = np.array([1, 1, 1, 1, 7, 7, 7, 7])
    prev = np.array([2, 2, 2, 2, 4, 4, 4, 4])
    nxt = np.array([2, 3, 2, 3, 6, 6, 4, 6])
    table = transition_table(keys, prev, nxt)
    assert table["best"].tolist() == [2, 6] and table["copy_count"].tolist() == [2, 1]
    assert table["total"].tolist() == [4, 4]
    acc = transition_accuracy(table, keys, prev, nxt, min_count=1)
    assert acc["copy_correct"] == 3 and acc["table_correct"] == 5 and acc["deviations"] == 4
    # No triple crosses an episode boundary: 6 frames in segments of 3 give 2 triples per position.
    k, _, _ = token_triples(np.zeros((6, 2), int), np.array([0, 0, 0, 1, 1, 1]))
    assert len(k) == 4
    with pytest.raises(ValueError, match="segment ids"):
        token_triples(np.zeros((4, 3), int), np.zeros(3, int))
    with pytest.raises(ValueError, match=">= 0"):
        token_triples(-np.ones((4, 3), int), np.zeros(4, int))


def test_triples_within_segments_never_span_an_episode_change():
    seg = np.array([0, 0, 0, 1, 1, 1, 1, 2])
    # t = 2..7: (0,0,0) yes, (0,0,1) no, (0,1,1) no, (1,1,1) yes, (1,1,1) yes, (1,1,2) no
    np.testing.assert_array_equal(triples_within_segments(seg), [True, False, False, True, True, False])
    assert triples_within_segments(np.zeros(2)).shape == (0,)
