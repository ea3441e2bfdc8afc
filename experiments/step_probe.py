"""Can anything beat copy-last on video tokens? A per-FSQ-channel step classifier as a probe.

    python -m experiments.step_probe --data DATA_ROOT [--hidden 256] [--epochs 20] [--drop GROUPS]

The lookup tables of ``experiments.token_changes`` key on whole tokens and never beat copy-last;
they cannot generalise from one token to a similar one. This probe predicts, for each token of
frame t, the step of each FSQ channel's level from frame t-1 (-1, 0 or +1; larger steps count as
wrong) with a small MLP on features a world model also has:

* ``own``: the token's level digits at t-1 (scaled to [0, 1]);
* ``nb``: the 8 grid neighbours' digits at t-1 minus its own (edges repeat the border);
* ``hist``: its own step from t-2 to t-1; ``nbh``: the neighbours' steps from t-2 to t-1;
* ``glob``: the actions of frames t-1 and t and the joint velocities of t-1;
* ``pos``: its cell's row and column.

Trained on the training archives, scored on the held-out ones (``--holdout-every`` as the trainers)
against copying t-1. At margin ``b`` the probe's token is taken only where its log-probability
exceeds the copy's (all steps 0) by more than ``b``. ``--drop`` leaves feature groups out.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from chronodreamer_jax.data.windows import triples_within_segments
from experiments.token_changes import level_digits

FEATURE_GROUPS = ("own", "nb", "hist", "nbh", "glob", "pos")
_NEIGHBOURS = tuple((dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0))


def _shifted(grid_FHWC):
    """The 8 neighbours of each cell, edges repeated: ``(F, H, W, C)`` -> ``(F, H, W, 8 C)``."""
    _, H, W, _ = grid_FHWC.shape
    pad = np.pad(grid_FHWC, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="edge")
    return np.concatenate([pad[:, 1 + dy:1 + dy + H, 1 + dx:1 + dx + W] for dy, dx in _NEIGHBOURS], axis=-1)


def step_features(video_FHW, segment_ids_F, actions_FA, qdot_FJ, levels: Sequence[int],
                  drop: Sequence[str] = ()):
    """Probe inputs and targets over every (t-2, t-1, t) inside one segment and every cell.

    Args:
      video_FHW: ``(F, H, W)`` token ids of one stream, frames in order.
      segment_ids_F: ``(F,)`` episode id of each frame.
      actions_FA, qdot_FJ: ``(F, A)`` executed actions and ``(F, J)`` joint velocities.
      levels: the FSQ levels of the token ids.
      drop: feature groups (:data:`FEATURE_GROUPS`) to leave out.

    Returns:
      ``(features (N, D) float32, steps (N, C) int32 in {0, 1, 2} (the level step at t, -1..1,
      clipped and shifted by one), small (N,) bool: every channel's step is within -1..1)``,
      N = triples x H x W.
    """
    video_FHW = np.asarray(video_FHW)
    F, H, W = video_FHW.shape
    seg = np.asarray(segment_ids_F)
    unknown = sorted(set(drop) - set(FEATURE_GROUPS))
    if unknown:
        raise ValueError(f"unknown feature groups {unknown}; the groups are {FEATURE_GROUPS}")
    if seg.shape != (F,) or np.shape(actions_FA)[0] != F or np.shape(qdot_FJ)[0] != F:
        raise ValueError(f"need (F,) segment ids, (F, A) actions and (F, J) qdot for F={F} frames, got "
                         f"{seg.shape}, {np.shape(actions_FA)}, {np.shape(qdot_FJ)}")
    levels_C = np.asarray(levels)
    digits = level_digits(video_FHW.reshape(F, -1), levels).reshape(F, H, W, -1).astype(np.float32)
    t = np.arange(2, F)[triples_within_segments(seg)]
    n = len(t)
    prev, prev2 = digits[t - 1], digits[t - 2]
    grid = lambda a: np.broadcast_to(np.asarray(a, np.float32)[:, None, None, :], (n, H, W, np.shape(a)[-1]))  # noqa: E731
    rows, cols = np.meshgrid(np.arange(H) / H, np.arange(W) / W, indexing="ij")
    groups = {
        "own": prev / (levels_C - 1),
        "nb": _shifted(prev) - np.tile(prev, len(_NEIGHBOURS)),
        "hist": prev - prev2,
        "nbh": _shifted(prev - prev2),
        "glob": grid(np.concatenate([np.asarray(actions_FA)[t - 1], np.asarray(actions_FA)[t],
                                     np.asarray(qdot_FJ)[t - 1]], axis=-1)),
        "pos": np.broadcast_to(np.stack([rows, cols], -1)[None], (n, H, W, 2)),
    }
    x = np.concatenate([groups[g] for g in FEATURE_GROUPS if g not in drop], axis=-1).astype(np.float32)
    step = digits[t] - prev
    C = levels_C.size
    return (x.reshape(-1, x.shape[-1]), (np.clip(step, -1, 1) + 1).astype(np.int32).reshape(-1, C),
            (np.abs(step) <= 1).all(-1).reshape(-1))


def _logits(params, x_ND, num_channels):
    h = jax.nn.gelu(x_ND @ params["w1"] + params["b1"])
    h = jax.nn.gelu(h @ params["w2"] + params["b2"])
    return (h @ params["w3"] + params["b3"]).reshape(-1, num_channels, 3)


def init_probe(key, num_features: int, num_channels: int, hidden: int = 256):
    """MLP parameters; the output starts at "every channel stays" (logit 3 on step 0)."""
    k1, k2 = jax.random.split(key)
    return {"w1": jax.random.normal(k1, (num_features, hidden)) / np.sqrt(num_features), "b1": jnp.zeros(hidden),
            "w2": jax.random.normal(k2, (hidden, hidden)) / np.sqrt(hidden), "b2": jnp.zeros(hidden),
            "w3": jnp.zeros((hidden, 3 * num_channels)), "b3": jnp.tile(jnp.array([0.0, 3.0, 0.0]), num_channels)}


def train_probe(key, x_ND, steps_NC, *, hidden: int = 256, epochs: int = 20, batch: int = 2048, lr: float = 1e-3,
                norm=None):
    """Cross-entropy over the three steps of every channel, AdamW; returns ``(params, norm)`` where
    ``norm = (mean, std)`` of the training features (pass both to :func:`probe_counts`)."""
    x_ND = np.asarray(x_ND, np.float32)
    norm = (x_ND.mean(0), x_ND.std(0) + 1e-6) if norm is None else norm
    x_ND = (x_ND - norm[0]) / norm[1]
    num_channels = steps_NC.shape[1]
    k_init, k_perm = jax.random.split(key)
    params = init_probe(k_init, x_ND.shape[1], num_channels, hidden)
    opt = optax.adamw(lr, weight_decay=1e-4)
    state = opt.init(params)

    @jax.jit
    def update(params, state, x, y):
        def loss(p):
            logp = jax.nn.log_softmax(_logits(p, x, num_channels))
            return -jnp.take_along_axis(logp, y[..., None], -1).mean()
        grads = jax.grad(loss)(params)
        updates, state = opt.update(grads, state, params)
        return optax.apply_updates(params, updates), state

    rng = np.random.default_rng(int(jax.random.randint(k_perm, (), 0, 2**31 - 1)))
    batch = min(batch, len(x_ND))
    for _ in range(epochs):
        order = rng.permutation(len(x_ND))
        for i in range(0, len(x_ND) - batch + 1, batch):
            idx = order[i:i + batch]
            params, state = update(params, state, x_ND[idx], steps_NC[idx])
    return params, norm


def probe_counts(params, norm, x_ND, steps_NC, small_N, margins: Sequence[float] = (0.0, 0.5, 1.0, 2.0)) -> dict:
    """Counts of tokens right under copy-last and under the probe at each margin: the probe's token
    (each channel's most likely step) is taken where its log-probability beats the copy's by more
    than the margin. A token is right when every channel's step is right (steps beyond -1..1,
    ``small_N`` False, are always wrong for the probe)."""
    x = (np.asarray(x_ND, np.float32) - norm[0]) / norm[1]
    logp = np.asarray(jax.nn.log_softmax(_logits(params, jnp.asarray(x), steps_NC.shape[1])))
    best = logp.argmax(-1)
    gain = logp.max(-1).sum(-1) - logp[..., 1].sum(-1)
    copy_right = (steps_NC == 1).all(-1) & small_N
    out = {"tokens": int(len(x)), "copy_correct": int(copy_right.sum()), "margins": {}}
    for b in margins:
        use = gain > b
        pred = np.where(use[:, None], best, 1)
        right = (pred == steps_NC).all(-1) & small_N
        deviate = use & (best != 1).any(-1)
        out["margins"][str(b)] = {"correct": int(right.sum()), "deviations": int(deviate.sum()),
                                  "deviations_right": int((deviate & right).sum())}
    return out


def _archive_features(archive, drop):
    tokens = np.asarray(archive.tokens("video.bin"))
    levels = archive.metadata.get("tokenizer", {}).get("levels")
    if levels is None:
        raise ValueError(f"{archive.path}: its metadata names no tokenizer levels (tokenize it with make tokens)")
    episodes = [archive.episode(e) for e in range(archive.num_episodes)]
    actions = np.concatenate([ep["action"] for ep in episodes])
    qdot = np.concatenate([ep["qdot"] for ep in episodes])
    return step_features(tokens, archive.segment_ids(), actions, qdot, levels, drop)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="a tokenized DreamerBench folder")
    parser.add_argument("--holdout-every", type=int, default=4)
    parser.add_argument("--hidden", type=int, default=256)
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--margins", default="0,0.5,1,2")
    parser.add_argument("--drop", default="", help=f"comma list of feature groups to leave out, of {FEATURE_GROUPS}")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="write the counts as JSON here")
    args = parser.parse_args(argv)
    from chronodreamer_jax.data import open_dataset
    from chronodreamer_jax.data.windows import split_archives

    drop = [g for g in args.drop.split(",") if g]
    train_archives, held_archives = split_archives(open_dataset(args.data), args.holdout_every)
    if not train_archives or not held_archives:
        raise SystemExit(f"need training and held-out archives; got {len(train_archives)} and {len(held_archives)}")

    def stack(archives):
        parts = [_archive_features(a, drop) for a in archives]
        return [np.concatenate([p[i] for p in parts]) for i in range(3)]

    x_tr, y_tr, ok_tr = stack(train_archives)
    x_ho, y_ho, ok_ho = stack(held_archives)
    t0 = time.time()
    params, norm = train_probe(jax.random.key(args.seed), x_tr, y_tr, hidden=args.hidden, epochs=args.epochs)
    margins = [float(m) for m in args.margins.split(",")]
    result = {"features": x_tr.shape[1], "drop": drop, "epochs": args.epochs, "hidden": args.hidden,
              "train_seconds": time.time() - t0,
              "train": probe_counts(params, norm, x_tr, y_tr, ok_tr, margins),
              "held_out": probe_counts(params, norm, x_ho, y_ho, ok_ho, margins)}
    for split in ("train", "held_out"):
        r = result[split]
        n = max(r["tokens"], 1)
        cells = ", ".join(f"b={m}: {c['correct'] / n:.4f} ({c['deviations']:,} off the copy, {c['deviations_right']:,} right)"
                          for m, c in r["margins"].items())
        print(f"{split}: {r['tokens']:,} tokens, copy-last {r['copy_correct'] / n:.4f}; probe {cells}")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(result, fh, indent=1)
    return result


if __name__ == "__main__":
    main()
