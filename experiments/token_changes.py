"""How video tokens change between consecutive frames, in FSQ code space.

    python -m experiments.token_changes --data DATA_ROOT [--out FILE.json]

The world model has to name every token that differs from the copy of the previous frame. This
measures what such a change looks like in the tokenizer's code space, over every pair of
consecutive frames of one episode in the dataset's ``video.bin`` files:

* the fraction of tokens that change;
* of the changed tokens, how many of the FSQ channels change (1..C) and by how many levels in
  total (the L1 distance of the level digits);
* where a token moved exactly one level in one channel from t-2 to t-1, what it does at t: stays
  (the copy is right), repeats the same step, steps back, or does something else.

Levels are the digits of the token index in the FSQ mixed radix (``fsq.indices_to_digits``).
"""

from __future__ import annotations

import argparse
import json
from typing import Sequence

import numpy as np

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
    video_FS = np.asarray(video_FS)
    seg = np.asarray(segment_ids_F)
    if video_FS.ndim != 2 or seg.shape != video_FS.shape[:1]:
        raise ValueError(f"need video (F, S) and segment ids (F,), got {video_FS.shape} and {seg.shape}")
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
    triple = (seg[2:] == seg[1:-1]) & (seg[1:-1] == seg[:-2])
    before = digits[1:-1][triple] - digits[:-2][triple]  # t-2 -> t-1
    after = digits[2:][triple] - digits[1:-1][triple]  # t-1 -> t
    single = np.abs(before).sum(-1) == 1
    out["single_step"] = int(single.sum())
    out["then_stay"] = int(np.all(after == 0, -1)[single].sum())
    out["then_repeat"] = int(np.all(after == before, -1)[single].sum())
    out["then_back"] = int(np.all(after == -before, -1)[single].sum())
    return out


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
    args = parser.parse_args(argv)
    from chronodreamer_jax.data import open_dataset

    dataset = open_dataset(args.data)
    parts = []
    for archive in dataset.archives:
        tokens = archive.tokens("video.bin")
        levels = archive.metadata.get("tokenizer", {}).get("levels", PAPER_LEVELS)
        parts.append(change_stats(np.asarray(tokens).reshape(len(tokens), -1), np.asarray(archive.segment_ids()),
                                  levels))
    stats = merge_stats(parts)
    print("\n".join(summary_lines(stats)))
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(stats, fh, indent=1)
    return stats


if __name__ == "__main__":
    main()
