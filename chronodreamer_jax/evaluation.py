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
* :class:`ContactEventDetector` / :func:`fit_contact_event_detector` / :func:`fit_event_detectors` /
  :func:`detect_contact_events` / :func:`contact_event_probabilities`: the evaluation's contact-event rule, a logistic regression of the
  splat's channel means over a grid of cells, fitted per scenario on decoded training splats.
* :func:`first_contact_split`: per window, which future frames come before / from the first
  contact (PSNR is reported separately for the two, as the paper sees blur after contact).

Dimension keys: B = batch, T = frames, S = tokens per frame, K = factored vocabularies.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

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
    if scores.size != actual.size:
        raise ValueError(f"best_threshold needs one flag per score, got {scores.size} scores and {actual.size} flags")
    if np.isnan(scores).any():
        raise ValueError("best_threshold: the scores hold NaN")
    candidates = np.unique(np.concatenate([[-np.inf], scores]))
    # The counts above each candidate from sorted scores: O(N log N) for all candidates at once,
    # with precision_recall_f1's arithmetic elementwise (the same floats, so the same argmax).
    pos, neg = np.sort(scores[actual]), np.sort(scores[~actual])
    tp = pos.size - np.searchsorted(pos, candidates, side="right")
    fp = neg.size - np.searchsorted(neg, candidates, side="right")
    fn = pos.size - tp
    with np.errstate(divide="ignore", invalid="ignore"):
        precision = np.where(tp + fp > 0, tp / (tp + fp), 0.0)
        recall = np.where(tp + fn > 0, tp / (tp + fn), 0.0)
        f1 = np.where(precision + recall > 0, 2 * precision * recall / (precision + recall), 0.0)
    return float(candidates[int(np.argmax(f1))])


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


class ContactEventDetector(NamedTuple):
    """A per-frame contact-event rule on contact splats: ``logit = w . (f - mean) / scale + bias``
    over the :func:`contact_event_features` ``f`` of a ``grid x grid`` pooling, event where
    ``logit > threshold``. Plain arrays (a pytree), fitted by :func:`fit_contact_event_detector`.

    A constant rule (data of one class only) has zero weights and a threshold of -inf (always an
    event) or +inf (never)."""

    grid: int
    mean: np.ndarray  # (F,) feature means of the fitting frames
    scale: np.ndarray  # (F,) their standard deviations (floored)
    weights: np.ndarray  # (F,)
    bias: float
    threshold: float
    validation_f1: float  # F1 on the frames that chose the threshold (see the fit)


def contact_event_features(splats, grid: int = 8) -> np.ndarray:
    """``(..., H, W, 3)`` splats (uint8 or float in [0, 1]) -> ``(..., g * g * 3)`` float64: the mean
    of each channel over a ``g x g`` grid of cells, ``g = min(grid, H, W)`` (cells split the rows
    and columns as evenly as they go).

    Why cells and all three channels: the mean red mass of the whole image (``contact_event_scores``)
    mixes the arm's contacts with the objects' resting contacts on the table, which every splat
    draws. In the ego view the arm's contacts sit near the gripper, and their force direction (the
    green and blue channels) differs from the table's upward normal force."""
    x = viz.to_float01(splats).astype(np.float64)
    if x.ndim < 3 or x.shape[-1] != 3:
        raise ValueError(f"contact_event_features wants (..., H, W, 3) splats, got shape {x.shape}")
    if grid < 1:
        raise ValueError(f"grid must be >= 1, got {grid}")
    h, w = x.shape[-3:-1]
    g = min(grid, h, w)
    rows = np.linspace(0, h, g + 1).round().astype(int)
    cols = np.linspace(0, w, g + 1).round().astype(int)
    sums = np.add.reduceat(np.add.reduceat(x, rows[:-1], axis=-3), cols[:-1], axis=-2)
    area = np.diff(rows)[:, None, None] * np.diff(cols)[None, :, None]
    return (sums / area).reshape(x.shape[:-3] + (-1,))


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-np.clip(x, -50, 50)))


def fit_logistic(z, y, l2: float, iterations: int = 50):
    """Newton's method on the L2-penalised logistic loss of ``(N, D)`` features ``z`` (standardise
    them first) and ``(N,)`` 0/1 targets ``y`` (the bias is not penalised): ``(w (D,), b)``."""
    a = np.concatenate([z, np.ones((len(z), 1))], axis=1)
    penalty = np.full(a.shape[1], l2)
    penalty[-1] = 0.0
    theta = np.zeros(a.shape[1])
    for _ in range(iterations):
        p = _sigmoid(a @ theta)
        grad = a.T @ (p - y) + penalty * theta
        hess = (a * (p * (1 - p))[:, None]).T @ a + np.diag(penalty) + 1e-9 * np.eye(a.shape[1])
        step = np.linalg.solve(hess, grad)
        theta -= step
        if np.max(np.abs(step)) < 1e-8:
            break
    return theta[:-1], float(theta[-1])


def contact_event_logits(detector: ContactEventDetector, splats) -> np.ndarray:
    """``(..., H, W, 3)`` splats -> ``(...)`` the detector's logits."""
    f = contact_event_features(splats, detector.grid)
    if f.shape[-1] != detector.mean.shape[0]:
        raise ValueError(f"the detector was fitted on {detector.mean.shape[0]} features, these splats give "
                         f"{f.shape[-1]} (splats smaller than its {detector.grid}x{detector.grid} grid?)")
    return standardised_logits(f, detector.mean, detector.scale, detector.weights, detector.bias)


def contact_event_probabilities(detector: ContactEventDetector, splats) -> np.ndarray:
    """``(..., H, W, 3)`` splats -> ``(...)`` the detector's event probabilities ``sigmoid(logit)``."""
    return _sigmoid(contact_event_logits(detector, splats))


def detect_contact_events(detector: ContactEventDetector, splats) -> np.ndarray:
    """``(..., H, W, 3)`` splats -> ``(...)`` bool: a contact event in the frame."""
    return contact_event_logits(detector, splats) > detector.threshold


def fit_contact_event_detector(features, flags, episodes, *, l2: float = 10.0,
                               validation_fraction: float = 0.25) -> ContactEventDetector:
    """Fits a :class:`ContactEventDetector` on ``(N, F)`` features (:func:`contact_event_features`
    of ``N`` splats: features rather than splats, so that a caller can pool them archive by
    archive) with their ``(N,)`` contact flags; ``(N,)`` episode ids split the frames by episode
    (the last ``validation_fraction`` of the episodes, at least one, when there are two or more):
    the weights are fitted on the first part and the threshold placed for the best F1 on the
    held-back part, so that it is not tuned on the frames the weights already fit. Where either
    part has one class only, the fitting frames do both.

    The defaults (a grid of 8 in the features, ``l2 = 10``) were chosen on such held-back episodes
    of the 300-frame data's training archives (docs/results.md, sixteenth session)."""
    _check_fit_options(l2, validation_fraction)
    f, flags, episodes = _check_fit_inputs(features, flags, episodes, "fit_contact_event_detector")
    return _fit_detector(f, flags, validation_rows(episodes, validation_fraction), l2)


def _check_fit_options(l2: float, validation_fraction: float) -> None:
    if not 0.0 <= validation_fraction < 1.0:
        raise ValueError(f"validation_fraction must be in [0, 1), got {validation_fraction}")
    if l2 <= 0:
        raise ValueError(f"l2 must be > 0, got {l2}")


def _grid_of(num_features: int) -> int:
    """The ``g`` of :func:`contact_event_features` that gives ``num_features = 3 g^2``."""
    return int(round(np.sqrt(num_features / 3)))


def _check_fit_inputs(features, flags, episodes, name: str):
    f = np.asarray(features, np.float64)
    flags = np.asarray(flags, np.float64).ravel() > 0
    episodes = np.asarray(episodes).ravel()
    if f.ndim != 2 or len(f) != flags.size or flags.size != episodes.size:
        raise ValueError(f"{name} wants (N, F) features with N flags and N episode ids, "
                         f"got shapes {f.shape}, {flags.shape}, {episodes.shape}")
    grid = _grid_of(f.shape[1])
    if f.shape[1] == 0 or 3 * grid * grid != f.shape[1]:
        raise ValueError(f"{name}: {f.shape[1]} features are not contact_event_features of a g x g grid (3 g^2)")
    if flags.size == 0:
        raise ValueError(f"{name} needs at least one frame")
    if not np.isfinite(f).all():
        raise ValueError(f"{name}: the features hold NaN or inf")
    return f, flags, episodes


def validation_rows(episodes, fraction: float) -> np.ndarray:
    """``(N,)`` bool: the frames of the last ``fraction`` of the episodes (in order of appearance,
    at least one episode, none when there is a single episode or ``fraction`` is 0)."""
    episodes = np.asarray(episodes).ravel()
    ids = list(dict.fromkeys(episodes.tolist()))
    n_val = max(1, int(round(fraction * len(ids)))) if fraction > 0 and len(ids) > 1 else 0
    return np.isin(episodes, ids[len(ids) - n_val:]) if n_val else np.zeros(episodes.size, bool)


def fit_thresholded_logistic(f, flags, val, l2: float):
    """A logistic regression of ``(N, F)`` features on ``(N,)`` bool flags, standardised by the
    fitting rows: weights on the rows outside ``(N,)`` bool ``val``, threshold for the best F1 on
    ``val``; where either part has one class only, all rows do both. Returns ``(mean, scale,
    weights, bias, threshold, f1 on the threshold's rows)``; score new rows with
    :func:`standardised_logits`."""
    two_classes = lambda rows: rows.any() and flags[rows].any() and not flags[rows].all()  # noqa: E731
    split = two_classes(~val) and two_classes(val)
    fit_rows = ~val if split else np.ones(flags.size, bool)
    choose = val if split else fit_rows
    mean = f[fit_rows].mean(0)
    scale = np.maximum(f[fit_rows].std(0), 1e-6)
    weights, bias = fit_logistic((f[fit_rows] - mean) / scale, flags[fit_rows].astype(np.float64), l2)
    logits = standardised_logits(f, mean, scale, weights, bias)
    threshold = best_threshold(logits[choose], flags[choose])
    f1 = precision_recall_f1(logits[choose] > threshold, flags[choose])["f1"]
    return mean, scale, weights, bias, threshold, f1


def standardised_logits(f, mean, scale, weights, bias) -> np.ndarray:
    """``(..., F)`` features -> ``(...)`` logits ``w . (f - mean) / scale + bias``."""
    return ((f - mean) / scale) @ weights + bias


def _fit_detector(f, flags, val, l2: float) -> ContactEventDetector:
    grid = _grid_of(f.shape[1])
    if flags.all() or not flags.any():
        zero = np.zeros(f.shape[1])
        return ContactEventDetector(grid, zero, np.ones_like(zero), zero, 0.0,
                                    -np.inf if flags.all() else np.inf, 1.0)
    return ContactEventDetector(grid, *fit_thresholded_logistic(f, flags, val, l2))


def fit_event_detectors(features_by_group: dict, flags_by_group: dict, episodes_by_group: dict, *,
                        l2: float = 10.0, validation_fraction: float = 0.25) -> dict:
    """Per group (scenario) a :func:`fit_contact_event_detector` of its own ``(N, F)`` features, and
    under ``"pooled"`` one of all groups together (each group holding back its own last episodes);
    a group whose frames are all of one class gets the pooled one (as in :func:`event_thresholds`)."""
    if not features_by_group or not (set(features_by_group) == set(flags_by_group) == set(episodes_by_group)):
        raise ValueError("fit_event_detectors needs the same non-empty groups of features, flags and episodes, got "
                         f"{sorted(features_by_group)}, {sorted(flags_by_group)} and {sorted(episodes_by_group)}")
    _check_fit_options(l2, validation_fraction)
    groups = sorted(features_by_group)
    checked = {g: _check_fit_inputs(features_by_group[g], flags_by_group[g], episodes_by_group[g], f"group {g!r}")
               for g in groups}
    if len({c[0].shape[1] for c in checked.values()}) > 1:
        raise ValueError("fit_event_detectors: the groups' features come from different grids")
    vals = {g: validation_rows(checked[g][2], validation_fraction) for g in groups}
    pooled = _fit_detector(np.concatenate([checked[g][0] for g in groups]),
                           np.concatenate([checked[g][1] for g in groups]),
                           np.concatenate([vals[g] for g in groups]), l2)
    out = {"pooled": pooled}
    for g in groups:
        f, flags, _ = checked[g]
        out[g] = _fit_detector(f, flags, vals[g], l2) if flags.any() and not flags.all() else pooled
    return out


def first_contact_split(collision_BT) -> np.ndarray:
    """``(B, T)`` bool collision flags of future frames -> ``(B, T)`` bool "at or after the first
    contact" (all False for a window without contact)."""
    c = np.asarray(collision_BT, bool)
    return np.cumsum(c, axis=1) > 0


def contact_onsets(collision_BT, history_frames: int) -> np.ndarray:
    """``(B, T)`` collision flags of whole windows -> ``(B,)`` bool: a contact starts in the future
    frames (``t >= history_frames``: a frame with contact after one without, the last history
    frame counting as the one before the first future frame)."""
    c = np.asarray(collision_BT, bool)
    if c.ndim != 2 or not 1 <= history_frames < c.shape[1]:
        raise ValueError(f"need (B, T) flags with 1 <= history_frames < T, got {c.shape} and {history_frames}")
    return (c[:, history_frames:] & ~c[:, history_frames - 1 : -1]).any(axis=1)


def contact_example_window(collision_BT, history_frames: int) -> int | None:
    """The window to draw as the contact example: ``(B, T)`` collision flags of whole windows -> an index.

    The first window whose future frames (``t >= history_frames``) hold a contact onset (a frame
    with contact after one without, the last history frame counting as the one before); failing
    that, the first whose future holds any contact; ``None`` when no window has a future contact.
    The paper's figures of contact cases are of such windows: a contact starting is where a world
    model is tested, and the first window of a scenario often has none."""
    c = np.asarray(collision_BT, bool)
    onset = contact_onsets(c, history_frames)
    for candidates in (onset, c[:, history_frames:].any(axis=1)):
        if candidates.any():
            return int(np.argmax(candidates))
    return None


def auroc(scores, labels) -> float:
    """Area under the ROC curve (the probability a positive outranks a negative; ties count half)."""
    scores, labels = np.asarray(scores, np.float64).ravel(), np.asarray(labels, bool).ravel()
    pos, neg = scores[labels], scores[~labels]
    if pos.size == 0 or neg.size == 0:
        return float("nan")
    greater = (pos[:, None] > neg[None, :]).sum()
    ties = (pos[:, None] == neg[None, :]).sum()
    return float((greater + 0.5 * ties) / (pos.size * neg.size))
