"""Evaluation metrics of the world model, each with its copy-last-frame baseline.

* :func:`next_frame_metrics`: teacher forcing proper. For each future frame t >= T_h the model
  sees the clean frames < t and a fully masked frame t (MaskGIT's first step) and predicts all of
  frame t's tokens; the baseline copies frame t-1's clean tokens, exactly the information the
  model has. This is the headline "teacher-forced accuracy".
* :func:`teacher_forced_metrics`: masked-token accuracy (all K factors right) and cross-entropy
  for video and contact tokens under the training masks, with two copy baselines: the previous
  frame's clean token (which the model may not see: under the training masks the previous frame
  is often masked too, so this one is an upper bound of copying, not a fair baseline) and the
  most recent token the model does see at that position (``*_copy_visible_correct``).
* :func:`contact_event_scores` / :func:`best_threshold` / :func:`event_thresholds` /
  :func:`precision_recall_f1`: per-frame contact events from contact splats (red-channel mass,
  thresholded per scenario) against the simulator's arm-object contact flag.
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
from chronodreamer_jax.model.maskgit import factorize, factorized_cross_entropy, keep_copy_within_margin
from chronodreamer_jax.model.transformer import last_visible_tokens  # the copy-visible baseline


@functools.partial(jax.jit, static_argnames=("cfg",))
def teacher_forced_metrics(params, cfg: wm.WorldModelConfig, batch: dict, key) -> dict:
    """Per-batch sums over masked positions (so that batches can be pooled exactly).

    Returns counts and sums: ``masked`` (positions), ``video_correct``, ``contact_correct``,
    ``video_copy_correct``, ``contact_copy_correct`` (copy-last-frame baseline),
    ``video_nll``, ``contact_nll`` (summed factorized cross-entropy).
    """
    inputs_BTS, mask_BTS = wm.corrupt_and_mask(key, cfg, batch["video_tokens"])
    out = wm.apply(params, cfg, inputs_BTS, batch["actions"], batch["joints"], train=False,
                   contact_tokens=batch["contact_tokens"])
    mask = mask_BTS.astype(jnp.float32)

    def score(logits_BTSKV, targets_BTS):
        nll, correct = factorized_cross_entropy(logits_BTSKV, targets_BTS, cfg)
        return jnp.sum(correct * mask), jnp.sum(nll * mask)

    v_ok, v_nll = score(out["video_logits"], batch["video_tokens"])
    c_ok, c_nll = score(out["contact_logits"], batch["contact_tokens"])
    prev_v = jnp.concatenate([batch["video_tokens"][:, :1], batch["video_tokens"][:, :-1]], axis=1)
    prev_c = jnp.concatenate([batch["contact_tokens"][:, :1], batch["contact_tokens"][:, :-1]], axis=1)
    visible_v = last_visible_tokens(inputs_BTS, mask_id=cfg.mask_id)
    return {
        "masked": jnp.sum(mask),
        "video_correct": v_ok, "contact_correct": c_ok,
        "video_nll": v_nll, "contact_nll": c_nll,
        "video_copy_correct": jnp.sum((prev_v == batch["video_tokens"]) * mask),
        "contact_copy_correct": jnp.sum((prev_c == batch["contact_tokens"]) * mask),
        "video_copy_visible_correct": jnp.sum((visible_v == batch["video_tokens"]) * mask),
    }


@functools.partial(jax.jit, static_argnames=("cfg", "history_frames"))
def next_frame_metrics(params, cfg: wm.WorldModelConfig, batch: dict, history_frames: int | None = None) -> dict:
    """Teacher-forced next-frame prediction of every future frame (sums, poolable over batches).

    For each t in [T_h, T) one forward pass sees the clean frames < t and frame t fully masked
    (frames after t are masked too; causality hides them anyway) and predicts every token of
    frame t, video and contact; no corruption. Baseline: frame t-1's clean tokens; for contact also
    the last history frame's (``contact_copy_known_correct``: contact tokens of frames >= T_h are
    never a model input, so frame t-1's are more than the model can know for t > T_h). Returns
    ``tokens`` (predicted positions), ``video_correct``, ``contact_correct``, ``video_nll``,
    ``contact_nll``, ``video_copy_correct``, ``contact_copy_correct``, and per future frame
    ``video_correct_T`` / ``video_copy_correct_T`` (T_f,). ``video_correct`` counts the model's
    decision (``cfg.copy_margin``'s rule: its argmax only where it beats frame t-1's token by more
    than the margin); ``video_argmax_correct`` the plain argmax (the same at margin 0);
    ``contact_correct`` the decision of ``cfg.contact_copy_margin`` against the known contact.
    """
    t_h = cfg.num_history_frames if history_frames is None else history_frames
    video, contact = batch["video_tokens"], batch["contact_tokens"]
    B, T, S = video.shape
    time_T = jnp.arange(T)

    def prev_video(t):
        return jax.lax.dynamic_index_in_dim(video, t - 1, axis=1, keepdims=False)

    def one_frame(t):
        inputs = jnp.where((time_T >= t)[None, :, None], cfg.mask_id, video)
        out = wm.apply(params, cfg, inputs, batch["actions"], batch["joints"], train=False, history_frames=t_h,
                       contact_tokens=contact)
        at_t = lambda a: jax.lax.dynamic_index_in_dim(a, t, axis=1, keepdims=False)  # noqa: E731

        def score(logits_BSKV, targets_BS):
            nll, correct = factorized_cross_entropy(logits_BSKV, targets_BS, cfg)
            return correct.sum(), nll.sum()

        def decided_correct(logits_BSKV, copy_BS, margin, targets_BS):
            """Correct tokens of the model's decision: its argmax only where it beats the copy by the margin."""
            decided = keep_copy_within_margin(jax.nn.log_softmax(logits_BSKV.astype(jnp.float32), axis=-1),
                                              jnp.argmax(logits_BSKV, axis=-1), copy_BS, margin, cfg)
            return jnp.sum(jnp.all(decided == factorize(targets_BS, cfg), axis=-1))

        v_ok, v_nll = score(at_t(out["video_logits"]), at_t(video))
        v_argmax_ok = v_ok
        if cfg.copy_margin > 0:
            v_ok = decided_correct(at_t(out["video_logits"]), prev_video(t), cfg.copy_margin, at_t(video))
        c_ok, c_nll = score(at_t(out["contact_logits"]), at_t(contact))
        # The contact the model can know: frames >= T_h have no contact input, so copy frame T_h - 1's.
        known = jax.lax.dynamic_index_in_dim(contact, jnp.minimum(t, t_h) - 1, axis=1, keepdims=False)
        if cfg.contact_copy_margin > 0:
            c_ok = decided_correct(at_t(out["contact_logits"]), known, cfg.contact_copy_margin, at_t(contact))
        v_copy = jnp.sum(at_t(video) == prev_video(t))
        c_copy = jnp.sum(at_t(contact) == jax.lax.dynamic_index_in_dim(contact, t - 1, axis=1, keepdims=False))
        c_copy_known = jnp.sum(at_t(contact) == known)
        counts = jnp.stack([v_ok, c_ok, v_copy, c_copy, c_copy_known, v_argmax_ok]).astype(jnp.float32)
        return counts, jnp.stack([v_nll, c_nll])

    counts_FX, nll_FX = jax.lax.map(one_frame, jnp.arange(t_h, T))
    return {
        "tokens": jnp.asarray((T - t_h) * B * S, jnp.float32),
        "video_correct": counts_FX[:, 0].sum(), "contact_correct": counts_FX[:, 1].sum(),
        "video_copy_correct": counts_FX[:, 2].sum(), "contact_copy_correct": counts_FX[:, 3].sum(),
        "contact_copy_known_correct": counts_FX[:, 4].sum(),
        "video_nll": nll_FX[:, 0].sum(), "contact_nll": nll_FX[:, 1].sum(),
        "video_correct_T": counts_FX[:, 0], "video_copy_correct_T": counts_FX[:, 2],
        "video_argmax_correct": counts_FX[:, 5].sum(),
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


def event_thresholds(scores_by_group: dict, flags_by_group: dict) -> dict:
    """Per group (scenario) the :func:`best_threshold` of its own ``(scores, flags)``, and under
    ``"pooled"`` the threshold of all groups together.

    The resting contacts that every splat draws differ by scene (a box on its face, a can on its
    end, a bottle on its side), so one red-mass threshold for all scenes misses in some of them. A
    group whose frames are all of one class (no contact, or contact throughout) cannot place a
    threshold of its own and gets the pooled one.
    """
    if not scores_by_group or set(scores_by_group) != set(flags_by_group):
        raise ValueError("event_thresholds needs the same non-empty groups of scores and flags, got "
                         f"{sorted(scores_by_group)} and {sorted(flags_by_group)}")
    scores = {g: np.asarray(s, np.float64).ravel() for g, s in scores_by_group.items()}
    flags = {g: np.asarray(flags_by_group[g], np.float64).ravel() > 0 for g in scores}
    for g in scores:
        if scores[g].shape != flags[g].shape:
            raise ValueError(f"group {g!r}: {scores[g].size} scores for {flags[g].size} flags")
    pooled = best_threshold(np.concatenate(list(scores.values())), np.concatenate([flags[g] for g in scores]))
    out = {"pooled": pooled}
    for g in scores:
        both = flags[g].any() and not flags[g].all()
        out[g] = best_threshold(scores[g], flags[g]) if both else pooled
    return out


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
