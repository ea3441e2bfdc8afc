"""Evaluation metrics of the world model, each with its copy-last-frame baseline.

* :func:`teacher_forced_metrics`: masked-token accuracy (all K factors right) and cross-entropy
  for video and contact tokens under the training masks, and the accuracy of copying the
  previous frame's clean token at the same masked positions.
* :func:`contact_event_scores` / :func:`best_threshold` / :func:`precision_recall_f1`: per-frame
  contact events from contact splats (red-channel mass) against the simulator's arm-object
  contact flag.
* :func:`first_contact_split`: per window, which future frames come before / from the first
  contact (PSNR is reported separately for the two, as the paper sees blur after contact).

Dimension keys: B = batch, T = frames, S = tokens per frame, K = factored vocabularies.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from chronodreamer_jax import model as wm
from chronodreamer_jax import viz


@functools.partial(jax.jit, static_argnames=("cfg",))
def teacher_forced_metrics(params, cfg: wm.WorldModelConfig, batch: dict, key) -> dict:
    """Per-batch sums over masked positions (so that batches can be pooled exactly).

    Returns counts and sums: ``masked`` (positions), ``video_correct``, ``contact_correct``,
    ``video_copy_correct``, ``contact_copy_correct`` (copy-last-frame baseline),
    ``video_nll``, ``contact_nll`` (summed factorized cross-entropy).
    """
    inputs_BTS, mask_BTS = wm.corrupt_and_mask(key, cfg, batch["video_tokens"])
    out = wm.apply(params, cfg, inputs_BTS, batch["actions"], batch["joints"], train=False)
    mask = mask_BTS.astype(jnp.float32)

    def score(logits_BTSKV, targets_BTS):
        logp = jax.nn.log_softmax(logits_BTSKV.astype(jnp.float32), axis=-1)
        factors = wm.factorize(targets_BTS, cfg)
        nll = -jnp.take_along_axis(logp, factors[..., None], axis=-1)[..., 0].sum(-1)
        correct = jnp.all(jnp.argmax(logp, axis=-1) == factors, axis=-1)
        return jnp.sum(correct * mask), jnp.sum(nll * mask)

    v_ok, v_nll = score(out["video_logits"], batch["video_tokens"])
    c_ok, c_nll = score(out["contact_logits"], batch["contact_tokens"])
    prev_v = jnp.concatenate([batch["video_tokens"][:, :1], batch["video_tokens"][:, :-1]], axis=1)
    prev_c = jnp.concatenate([batch["contact_tokens"][:, :1], batch["contact_tokens"][:, :-1]], axis=1)
    return {
        "masked": jnp.sum(mask),
        "video_correct": v_ok, "contact_correct": c_ok,
        "video_nll": v_nll, "contact_nll": c_nll,
        "video_copy_correct": jnp.sum((prev_v == batch["video_tokens"]) * mask),
        "contact_copy_correct": jnp.sum((prev_c == batch["contact_tokens"]) * mask),
    }


def contact_event_scores(splats) -> np.ndarray:
    """``(..., H, W, 3)`` splats (uint8 or float in [0, 1]) -> ``(...)`` mean red channel."""
    return viz.to_float01(splats)[..., 0].mean(axis=(-1, -2))


def precision_recall_f1(predicted, actual) -> dict:
    predicted, actual = np.asarray(predicted, bool).ravel(), np.asarray(actual, bool).ravel()
    tp = int(np.sum(predicted & actual))
    fp = int(np.sum(predicted & ~actual))
    fn = int(np.sum(~predicted & actual))
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return {"precision": precision, "recall": recall, "f1": f1, "tp": tp, "fp": fp, "fn": fn,
            "positives": int(actual.sum()), "frames": int(actual.size)}


def best_threshold(scores, actual) -> float:
    """The score threshold (``score > t`` = event) with the best F1 on ``(scores, actual)``."""
    scores, actual = np.asarray(scores, np.float64).ravel(), np.asarray(actual, bool).ravel()
    if scores.size == 0:
        raise ValueError("best_threshold needs at least one frame")
    candidates = np.unique(np.concatenate([[-np.inf], scores]))
    f1s = [precision_recall_f1(scores > t, actual)["f1"] for t in candidates]
    return float(candidates[int(np.argmax(f1s))])


def first_contact_split(collision_BT) -> np.ndarray:
    """``(B, T)`` bool collision flags of future frames -> ``(B, T)`` bool "at or after the first
    contact" (all False for a window without contact)."""
    c = np.asarray(collision_BT, bool)
    return np.cumsum(c, axis=1) > 0


def auroc(scores, labels) -> float:
    """Area under the ROC curve (the probability a positive outranks a negative; ties count half)."""
    scores, labels = np.asarray(scores, np.float64).ravel(), np.asarray(labels, bool).ravel()
    pos, neg = scores[labels], scores[~labels]
    if pos.size == 0 or neg.size == 0:
        return float("nan")
    greater = (pos[:, None] > neg[None, :]).sum()
    ties = (pos[:, None] == neg[None, :]).sum()
    return float((greater + 0.5 * ties) / (pos.size * neg.size))
