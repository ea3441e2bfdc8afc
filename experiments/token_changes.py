"""How video tokens change between consecutive frames, in FSQ code space.

    python -m experiments.token_changes --data DATA_ROOT [--out FILE.json]

The world model has to name every token that differs from the copy of the previous frame. This
measures what such a change looks like in the tokenizer's code space, over every pair of
consecutive frames of one episode in the dataset's ``video.bin`` files:

* the fraction of tokens that change;
* of the changed tokens, how many of the FSQ channels change (1..C) and by how many levels in
  total (the L1 distance of the level digits);
* where a token moved exactly one level in one channel from t-2 to t-1, what it does at t: stays
  (the copy is right), repeats the same step, steps back, or does something else;
* whether the token at t follows from the two before it at all: a lookup table, filled on the
  training archives, of the most common token at t after each pair (t-2, t-1) at a position, and
  its accuracy on the held-out archives against copying t-1 (``--holdout-every``, as the trainers
  hold out archives). Copy-last is the baseline the world model has to beat; if no table over the
  token history beats it, what changes is not predictable from the tokens of that history.

Levels are the digits of the token index in the FSQ mixed radix (``fsq.indices_to_digits``).
"""

from __future__ import annotations

import argparse
import json
from typing import Sequence

import numpy as np

from chronodreamer_jax.data.windows import triples_within_segments
from chronodreamer_jax.tokenizer import fsq
from chronodreamer_jax.tokenizer.fsq import PAPER_LEVELS


def level_digits(indices, levels: Sequence[int] = PAPER_LEVELS) -> np.ndarray:
    """``(..., C)`` int64 level digits ``d_c in [0, L_c)`` of FSQ token indices ``(...)``; raises
    ``ValueError`` for an id outside the codebook (the digits would silently wrap)."""
    indices = np.asarray(indices, np.int64)
    size = fsq.codebook_size(levels)
    if indices.size and (indices.min() < 0 or indices.max() >= size):
        raise ValueError(f"token ids must lie in [0, {size}), got {indices.min()}..{indices.max()}")
    return np.asarray(fsq.indices_to_digits(indices, levels)).astype(np.int64)


def _stream(video_FS, segment_ids_F):
    """``(F, S)`` int64 token ids and ``(F,)`` segment ids of one stream, shapes checked."""
    video_FS = np.asarray(video_FS, np.int64)
    seg = np.asarray(segment_ids_F)
    if video_FS.ndim != 2 or seg.shape != video_FS.shape[:1]:
        raise ValueError(f"need video (F, S) and segment ids (F,), got {video_FS.shape} and {seg.shape}")
    return video_FS, seg


def change_stats(video_FS, segment_ids_F, levels: Sequence[int] = PAPER_LEVELS) -> dict:
    """Counts of token changes between consecutive frames of the same segment.

    Args:
      video_FS: ``(F, S)`` token ids of one stream, frames in order.
      segment_ids_F: ``(F,)`` episode id of each frame; no pair crosses a change of id.

    Returns:
      a dict of integer counts: ``tokens`` (pairs x positions), ``changed``, ``channels_changed``
      (``{k: count}``, k = 1..C), ``l1`` (``{d: count}``), and for the single-step tokens of t-1:
      ``single_step`` (their number), ``then_stay``, ``then_repeat``, ``then_back``.
    """
    video_FS, seg = _stream(video_FS, segment_ids_F)
    digits = level_digits(video_FS, levels)  # (F, S, C)
    num_channels = len(levels)
    out = {"tokens": 0, "changed": 0, "channels_changed": {k: 0 for k in range(1, num_channels + 1)},
           "l1": {}, "single_step": 0, "then_stay": 0, "then_repeat": 0, "then_back": 0}
    pair = seg[1:] == seg[:-1]
    step = digits[1:][pair] - digits[:-1][pair]  # (P, S, C)
    changed = np.any(step != 0, axis=-1)
    out["tokens"] = int(changed.size)
    out["changed"] = int(changed.sum())
    for k, c in zip(*np.unique(np.count_nonzero(step[changed], axis=-1), return_counts=True)):
        out["channels_changed"][int(k)] = int(c)
    for d, c in zip(*np.unique(np.abs(step[changed]).sum(-1), return_counts=True)):
        out["l1"][int(d)] = int(c)
    triple = triples_within_segments(seg)
    before = digits[1:-1][triple] - digits[:-2][triple]  # t-2 -> t-1
    after = digits[2:][triple] - digits[1:-1][triple]  # t-1 -> t
    single = np.abs(before).sum(-1) == 1
    out["single_step"] = int(single.sum())
    out["then_stay"] = int(np.all(after == 0, -1)[single].sum())
    out["then_repeat"] = int(np.all(after == before, -1)[single].sum())
    out["then_back"] = int(np.all(after == -before, -1)[single].sum())
    return out


_KEY_VOCAB = 1 << 17  # above every token id (65,536 at most): a pair key stays below 2**34


def token_triples(video_FS, segment_ids_F, positional: bool = False):
    """``(keys, prev, next)`` int64 arrays over every (t-2, t-1, t) inside one segment and every
    position: ``keys`` encodes the tokens at t-2 and t-1 (and the position when ``positional``),
    ``prev`` is the token at t-1 (the copy), ``next`` the token at t."""
    video_FS, seg = _stream(video_FS, segment_ids_F)
    if video_FS.size and (video_FS.min() < 0 or video_FS.max() >= _KEY_VOCAB):
        raise ValueError(f"token ids must be >= 0 and < {_KEY_VOCAB}, got {video_FS.min()}..{video_FS.max()}")
    F, S = video_FS.shape
    if F < 3:
        empty = np.zeros(0, np.int64)
        return empty, empty, empty
    ok = triples_within_segments(seg)
    a, b, c = video_FS[:-2][ok], video_FS[1:-1][ok], video_FS[2:][ok]
    keys = a * _KEY_VOCAB + b
    if positional:
        keys = keys * S + np.arange(S)[None, :]
    return keys.ravel(), b.ravel(), c.ravel()


def transition_table(keys, prev, nxt) -> dict:
    """For each distinct key: the most common next token (ties go to the copy), its count, the
    copy's count and the total. Arrays sorted by key."""
    keys, prev, nxt = (np.asarray(x, np.int64) for x in (keys, prev, nxt))
    if not len(keys):
        z = np.zeros(0, np.int64)
        return {"keys": z, "best": z, "best_count": z, "copy_count": z, "total": z}
    pairs, counts = np.unique(np.stack([keys, nxt], 1), axis=0, return_counts=True)
    pk, pn = pairs[:, 0], pairs[:, 1]
    # The copy token of a key: the t-1 token it encodes (recovered from any row with that key).
    group_keys, first = np.unique(keys, return_index=True)
    group = np.searchsorted(group_keys, pk)  # pairs are sorted by key: its group, 0..len(group_keys)-1
    is_copy = pn == prev[first][group]
    # Most common next per key; among equal counts the copy first, then the smaller id.
    order = np.lexsort((pn, ~is_copy, -counts, group))
    starts = np.r_[0, np.flatnonzero(np.diff(group[order])) + 1]
    best_rows = order[starts]
    return {"keys": group_keys, "best": pn[best_rows], "best_count": counts[best_rows],
            "copy_count": np.bincount(group, weights=counts * is_copy, minlength=len(group_keys)).astype(np.int64),
            "total": np.bincount(group, weights=counts, minlength=len(group_keys)).astype(np.int64)}


def transition_accuracy(table: dict, keys, prev, nxt, min_count: int = 2) -> dict:
    """Held-out accuracy of predicting each token at t with the table's most common next token
    when its key was seen at least ``min_count`` times in training and that token is not the copy,
    else with the copy; beside the copy's own accuracy. Counts: ``tokens``, ``copy_correct``,
    ``table_correct``, ``deviations`` (predictions other than the copy), ``deviations_right``."""
    keys, prev, nxt = (np.asarray(x, np.int64) for x in (keys, prev, nxt))
    pred = prev.copy()
    if len(table["keys"]) and len(keys):
        at = np.clip(np.searchsorted(table["keys"], keys), 0, len(table["keys"]) - 1)
        seen = table["keys"][at] == keys
        use = seen & (table["total"][at] >= min_count) & (table["best"][at] != prev)
        pred[use] = table["best"][at][use]
    deviate = pred != prev
    return {"tokens": int(len(keys)), "copy_correct": int(np.sum(prev == nxt)),
            "table_correct": int(np.sum(pred == nxt)), "deviations": int(np.sum(deviate)),
            "deviations_right": int(np.sum(deviate & (pred == nxt)))}


def merge_stats(parts: Sequence[dict]) -> dict:
    """Sums the counts of several :func:`change_stats` results (nested dicts key by key)."""
    total: dict = {}
    for part in parts:
        for key, value in part.items():
            if isinstance(value, dict):
                slot = total.setdefault(key, {})
                for k, v in value.items():
                    slot[k] = slot.get(k, 0) + v
            else:
                total[key] = total.get(key, 0) + value
    return total


def summary_lines(stats: dict) -> list[str]:
    changed = max(stats["changed"], 1)
    single = max(stats["single_step"], 1)
    lines = [f"tokens that change between consecutive frames: {stats['changed'] / max(stats['tokens'], 1):.1%} "
             f"of {stats['tokens']:,}",
             "of those, FSQ channels changed: " + ", ".join(
                 f"{k}: {v / changed:.1%}" for k, v in sorted(stats["channels_changed"].items()) if v),
             "of those, total level distance (L1): " + ", ".join(
                 f"{d}: {v / changed:.1%}" for d, v in sorted(stats["l1"].items())[:6]),
             f"after a one-level step in one channel (t-2 -> t-1; {stats['single_step']:,} tokens), at t: "
             f"stays {stats['then_stay'] / single:.1%}, repeats the step {stats['then_repeat'] / single:.1%}, "
             f"steps back {stats['then_back'] / single:.1%}"]
    return lines


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="a tokenized DreamerBench folder")
    parser.add_argument("--out", help="write the counts as JSON here")
    parser.add_argument("--holdout-every", type=int, default=4,
                        help="every N-th archive of a scenario is held out for the lookup table (as the trainers)")
    parser.add_argument("--min-count", default="1,2,5", help="lookup-table keys seen fewer times fall back to copy")
    args = parser.parse_args(argv)
    from chronodreamer_jax.data import open_dataset
    from chronodreamer_jax.data.windows import split_archives

    dataset = open_dataset(args.data)
    parts = []
    streams = {}
    for archive in dataset.archives:
        tokens = archive.tokens("video.bin")
        levels = archive.metadata.get("tokenizer", {}).get("levels", PAPER_LEVELS)
        streams[archive.path] = (np.asarray(tokens).reshape(len(tokens), -1), np.asarray(archive.segment_ids()))
        parts.append(change_stats(*streams[archive.path], levels))
    stats = merge_stats(parts)
    print("\n".join(summary_lines(stats)))
    train_archives, held_archives = split_archives(dataset, args.holdout_every)
    stats["lookup_table"] = {}
    for positional in (False, True):
        def triples(archives):
            got = [token_triples(*streams[a.path], positional=positional) for a in archives]
            return [np.concatenate([g[i] for g in got]) if got else np.zeros(0, np.int64) for i in range(3)]
        table = transition_table(*triples(train_archives))
        held = triples(held_archives)
        for min_count in (int(m) for m in args.min_count.split(",")):
            acc = transition_accuracy(table, *held, min_count=min_count)
            name = f"{'pair+position' if positional else 'pair'}, min count {min_count}"
            stats["lookup_table"][name] = acc
            n = max(acc["tokens"], 1)
            print(f"lookup table on (t-2, t-1{', position' if positional else ''}), min count {min_count}: held-out "
                  f"accuracy {acc['table_correct'] / n:.4f} against copy {acc['copy_correct'] / n:.4f} "
                  f"({acc['deviations']:,} of {acc['tokens']:,} tokens differ from the copy, "
                  f"{acc['deviations_right']:,} of them right)")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(stats, fh, indent=1)
    return stats


if __name__ == "__main__":
    main()
