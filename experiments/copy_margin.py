"""Is there a decision rule under which the world model beats copy-last on video tokens?

    python -m experiments.copy_margin --checkpoint RUN [--margins 0 0.5 1 2 4]

Teacher-forced next-frame predictions (as ``evaluation.next_frame_metrics``: frame t predicted
from the clean frames < t), on the run's training and held-out archives. At margin ``b`` the
model's token is taken only where its log-probability exceeds that of frame t-1's token (the
copy) by more than ``b``, else the copy (``--stream contact``: contact tokens against the last
contact the model is given): ``b = 0`` is the model's plain argmax, a large ``b`` is
copy-last. Prints, per split, the accuracy at each margin, how often the model leaves the copy
and how often it is then right, for the split and per scenario; ``--out`` writes the numbers as JSON.
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from chronodreamer_jax import model as wm
from chronodreamer_jax.model.maskgit import factorize, log_prob_gain_over_copy


def margin_stats(params, cfg: wm.WorldModelConfig, batch: dict, t, history_frames: int | None = None,
                 stream: str = "video"):
    """For frame ``t`` of ``batch`` (video_tokens, contact_tokens, actions, joints; ``(B, T, ...)``):
    ``(margin (B, S), model_correct (B, S), copy_correct (B, S))``, where margin is log p(model's
    argmax token) - log p(copy token) >= 0 (factors summed), with frames >= t masked. The copy is
    frame t-1's token for ``stream="video"``, and for ``"contact"`` the last contact the model is
    given (frame min(t, T_h) - 1: ``WorldModelConfig.contact_copy_margin``'s copy)."""
    t_h = cfg.num_history_frames if history_frames is None else history_frames
    video = batch["video_tokens"]
    inputs = jnp.where((jnp.arange(video.shape[1]) >= t)[None, :, None], cfg.mask_id, video)
    out = wm.apply(params, cfg, inputs, batch["actions"], batch["joints"], train=False, history_frames=t_h,
                   contact_tokens=batch["contact_tokens"])
    at = lambda a, i: jax.lax.dynamic_index_in_dim(a, i, axis=1, keepdims=False)  # noqa: E731
    if stream == "video":
        tokens, logits, copy_t = video, out["video_logits"], t - 1
    elif stream == "contact":
        tokens, logits, copy_t = batch["contact_tokens"], out["contact_logits"], jnp.minimum(t, t_h) - 1
    else:
        raise ValueError(f"stream must be 'video' or 'contact', got {stream!r}")
    logp_BSKV = jax.nn.log_softmax(at(logits, t).astype(jnp.float32), axis=-1)
    target_BSK, copy_BSK = factorize(at(tokens, t), cfg), factorize(at(tokens, copy_t), cfg)
    pred_BSK = jnp.argmax(logp_BSKV, axis=-1)
    return (log_prob_gain_over_copy(logp_BSKV, pred_BSK, copy_BSK), jnp.all(pred_BSK == target_BSK, -1),
            jnp.all(copy_BSK == target_BSK, -1))


def accuracy_at_margins(margin, model_correct, copy_correct, margins) -> list[dict]:
    """Per margin b: accuracy of "model where margin > b, else copy", the fraction of tokens where
    the model is used, and its accuracy there."""
    margin, model_correct, copy_correct = (np.asarray(a).ravel() for a in (margin, model_correct, copy_correct))
    rows = []
    for b in margins:
        use = margin > b
        rows.append({"margin": float(b), "accuracy": float(np.where(use, model_correct, copy_correct).mean()),
                     "model_used": float(use.mean()),
                     "model_right_where_used": float(model_correct[use].mean()) if use.any() else None})
    return rows


def split_stats(params, cfg, streams, batch_size: int = 8, stream: str = "video"):
    """``margin_stats`` over every non-overlapping window of ``streams`` and every future frame."""
    from chronodreamer_jax.data.windows import non_overlapping_windows, window_batch

    rows = non_overlapping_windows(streams, cfg.T)
    stats = jax.jit(lambda b, t: margin_stats(params, cfg, b, t, stream=stream))
    parts = ([], [], [])
    for i in range(0, len(rows), batch_size):
        real = rows[i:i + batch_size]
        padded = real + [real[-1]] * (batch_size - len(real))  # one compiled shape
        batch = window_batch(streams, padded, cfg.T)
        for t in range(cfg.num_history_frames, cfg.T):
            for part, value in zip(parts, jax.device_get(stats(batch, t))):
                part.append(np.asarray(value)[: len(real)].ravel())
    return tuple(np.concatenate(p) if p else np.zeros(0) for p in parts)


def main(argv=None) -> dict:
    from chronodreamer_jax.data import open_dataset
    from chronodreamer_jax.data.windows import streams_from_dataset
    from experiments.eval import load_world_model, split_archives

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True, help="world-model training run folder")
    parser.add_argument("--margins", type=float, nargs="+", default=[0.0, 0.5, 1.0, 2.0, 4.0])
    parser.add_argument("--stream", choices=("video", "contact"), default="video",
                        help="video tokens against frame t-1, or contact tokens against the last known contact")
    parser.add_argument("--out", default=None, help="write the result as JSON here")
    args = parser.parse_args(argv)
    params, cfg, config, step = load_world_model(args.checkpoint)
    dataset = open_dataset(config["data"]["root"])
    result = {"checkpoint": args.checkpoint, "step": step, "stream": args.stream, "splits": {}}
    for name, archives in zip(("train", "held_out"), split_archives(dataset, config)):
        # Per scenario, then the split as their union (the same windows either way: windows never
        # cross an archive).
        by_scenario = {}
        for archive in archives:
            by_scenario.setdefault(archive.scenario, []).append(archive)
        parts = {scen: split_stats(params, cfg, streams_from_dataset(dataset, cfg.vocab_size, cfg.S, group),
                                   stream=args.stream)
                 for scen, group in sorted(by_scenario.items())}
        margin, model_ok, copy_ok = (np.concatenate([p[i] for p in parts.values()]) for i in range(3))
        rows = accuracy_at_margins(margin, model_ok, copy_ok, args.margins)
        result["splits"][name] = {"tokens": int(margin.size), "copy_last": float(np.mean(copy_ok)), "margins": rows,
                                  "scenarios": {}}
        print(f"{name}: {margin.size} tokens, copy-last {np.mean(copy_ok):.4f}")
        for r in rows:
            right = "-" if r["model_right_where_used"] is None else f"{r['model_right_where_used']:.3f}"
            print(f"  b={r['margin']:<4g} accuracy {r['accuracy']:.4f}  model used on {r['model_used']:.3%}, right there {right}")
        for scen, (m, mo, co) in parts.items():
            srows = accuracy_at_margins(m, mo, co, args.margins)
            result["splits"][name]["scenarios"][scen] = {"tokens": int(m.size), "copy_last": float(np.mean(co)),
                                                         "margins": srows}
            print(f"  {scen:<18} copy-last {np.mean(co):.4f}  " +
                  "  ".join(f"b={r['margin']:g}: {r['accuracy']:.4f}" for r in srows))
    dataset.close()
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            json.dump(result, f, indent=2)
    return result


if __name__ == "__main__":
    main()
