"""The MaskGIT training objective: token corruption, the two masking cases, and the losses.

Dimension keys: B = batch, T = frames, S = tokens per frame, K = factored vocabularies,
V = factored vocabulary size, J = joint channels.

Masking (paper, "Masking Strategy"), per sample:
  * Random corruption first: each factor of each token is replaced by a uniform factor id with
    probability ``r * u`` (r = ``cfg.max_corruption_rate`` = 0.2, u ~ U(0, 1) once per batch), on all
    frames. Targets stay the clean tokens.
  * Case 1 (prob. 1 - rho_non_mlm): every frame t > 0 masks each position with p_t = cos(pi/2 u_t),
    u_t ~ U(0, 1) per sample and frame (E[p_t] = 2/pi); frame 0 is never masked.
  * Case 2 (prob. rho_non_mlm = 0.5): a boundary t* ~ U{T_h, ..., T-1}; frames < t* unmasked; frames
    t >= t* mask with a probability rising linearly from p0 = cos(pi/2 u) at t* to 1 at T-1:
    p_t = p0 + (1 - p0) (t - t*) / max(T - 1 - t*, 1)   (u ~ U(0, 1) per sample).
  * Case 3 (not in the paper; prob. ``cfg.next_frame_prob``, default 0, taking precedence over the
    other two): the same boundary t*, frames t >= t* fully masked: clean history, then the
    next-frame question the evaluation asks. Drawn from its own key, so with 0 the draws of the
    paper's cases are unchanged.
Losses: factorized cross-entropy (sum over K) averaged over masked positions for video and for
contact tokens, MSE of the joints (squared L2 over J) averaged over future frames t >= T_h; total
L_video + w_contact L_contact + w_joint L_joint.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from chronodreamer_jax.model.config import WorldModelConfig
from chronodreamer_jax.model.transformer import (StepPrior, check_inputs, check_tokens, copy_sources, copy_step_actions,
                                                 factorize, heads, step_prior_features, trunk, unfactorize)

f32 = jnp.float32


# Random draws are batched into few calls: each ``jax.random`` call compiles a separate generator.
def _corrupt_with(u_hit_BTSK, u_value_BTSK, cfg: WorldModelConfig, tokens_BTS, rate):
    factors_BTSK = factorize(tokens_BTS, cfg)
    sizes_K = jnp.asarray(cfg.radix, jnp.int32)  # a uniform value of each factor's own range
    random_ids = jnp.minimum((u_value_BTSK * sizes_K).astype(jnp.int32), sizes_K - 1)
    return unfactorize(jnp.where(u_hit_BTSK < rate, random_ids, factors_BTSK), cfg)


def corrupt_tokens(key, cfg: WorldModelConfig, tokens_BTS, rate):
    """Replaces each factor of each token by a uniform factor id with probability ``rate``."""
    u = jax.random.uniform(key, (*tokens_BTS.shape, cfg.num_factored_vocabs, 2))
    return _corrupt_with(u[..., 0], u[..., 1], cfg, tokens_BTS, rate)


def _mask_probabilities_from(u_BX, cfg: WorldModelConfig, num_frames: int, history_frames: int, case3_B=None):
    """Case mix from uniforms (B, T + 3): [case, u_1..u_T (case 1), t* draw, u (case 2)]; ``case3_B``
    (B,) bool (:func:`_next_frame_flags`): these samples take case 3 on the same t*."""
    t_T = jnp.arange(num_frames)
    case2_B = u_BX[:, 0] < cfg.non_mlm_prob
    u_BT = u_BX[:, 1:num_frames + 1]
    p1_BT = jnp.where(t_T[None] > 0, jnp.cos(0.5 * math.pi * u_BT), 0.0)
    span = num_frames - history_frames
    tstar_B1 = history_frames + jnp.minimum((u_BX[:, -2:-1] * span).astype(jnp.int32), span - 1)
    p0_B1 = jnp.cos(0.5 * math.pi * u_BX[:, -1:])
    ramp_BT = (t_T[None] - tstar_B1) / jnp.maximum(num_frames - 1 - tstar_B1, 1)
    p2_BT = jnp.where(t_T[None] >= tstar_B1, p0_B1 + (1.0 - p0_B1) * ramp_BT, 0.0)
    p_BT = jnp.where(case2_B[:, None], p2_BT, p1_BT)
    if case3_B is not None:  # frames >= t* fully masked, earlier ones clean
        p_BT = jnp.where(case3_B[:, None], (t_T[None] >= tstar_B1).astype(p_BT.dtype), p_BT)
    return p_BT, case2_B


def _next_frame_flags(key, cfg: WorldModelConfig, batch: int):
    """Case 3's (B,) flags, drawn from their own key (``fold_in(key, 3)``); None when
    ``cfg.next_frame_prob`` is 0, so the paper's draws stay exactly as they were."""
    if not cfg.next_frame_prob:
        return None
    return jax.random.uniform(jax.random.fold_in(key, 3), (batch,)) < cfg.next_frame_prob


def mask_probabilities(key, cfg: WorldModelConfig, batch: int, num_frames: int, history_frames: int):
    """Per-sample, per-frame masking probabilities (B, T) and the case-2 flags (B,) (see module doc;
    a case-3 sample keeps its case-2 flag, the draw it would have had)."""
    if not 1 <= history_frames < num_frames:
        raise ValueError(f"history_frames={history_frames} must be in [1, T={num_frames})")
    u_BX = jax.random.uniform(key, (batch, num_frames + 3))
    return _mask_probabilities_from(u_BX, cfg, num_frames, history_frames, _next_frame_flags(key, cfg, batch))


def corrupt_and_mask(key, cfg: WorldModelConfig, tokens_BTS, history_frames=None):
    """The model's training input: corrupted, masked tokens (mask id V) and the mask (B, T, S) bool."""
    history_frames = cfg.num_history_frames if history_frames is None else history_frames
    B, T, S = tokens_BTS.shape
    if not 1 <= history_frames < T:
        raise ValueError(f"history_frames={history_frames} must be in [1, T={T}) for a {T}-frame batch")
    K = cfg.num_factored_vocabs
    k_sample, k_token = jax.random.split(key)
    u_sample = jax.random.uniform(k_sample, (B, T + 4))  # [rate u (row 0 only), case mix ...]
    u_token = jax.random.uniform(k_token, (B, T, S, 2 * K + 1))  # [hit K, value K, mask]
    rate = cfg.max_corruption_rate * u_sample[0, 0]  # r * u, u once per batch
    corrupted_BTS = _corrupt_with(u_token[..., :K], u_token[..., K:2 * K], cfg, tokens_BTS, rate)
    p_BT, _ = _mask_probabilities_from(u_sample[:, 1:], cfg, T, history_frames, _next_frame_flags(k_sample, cfg, B))
    mask_BTS = u_token[..., -1] < p_BT[..., None]
    return jnp.where(mask_BTS, cfg.mask_id, corrupted_BTS), mask_BTS


def factorized_cross_entropy(logits_BTSKV, targets_BTS, cfg: WorldModelConfig):
    """Cross-entropy summed over the K factors per position (B, T, S), and all-factors-correct (bool)."""
    factors_BTSK = factorize(targets_BTS, cfg)
    logp = jax.nn.log_softmax(logits_BTSKV.astype(f32), axis=-1)
    nll_BTSK = -jnp.take_along_axis(logp, factors_BTSK[..., None], axis=-1)[..., 0]
    correct_BTS = jnp.all(jnp.argmax(logits_BTSKV, axis=-1) == factors_BTSK, axis=-1)
    return nll_BTSK.sum(-1), correct_BTS


def log_prob_gain_over_copy(logp_BSKV, proposed_BSK, copy_BSK):
    """log p(proposed) - log p(copy), each summed over the K factors: log-probabilities
    (..., K, V), factor ids (..., K) -> (...)."""
    pick = lambda idx: jnp.take_along_axis(logp_BSKV, idx[..., None], axis=-1)[..., 0].sum(-1)  # noqa: E731
    return pick(proposed_BSK) - pick(copy_BSK)


def keep_copy_within_margin(logp_BSKV, proposed_BSK, copy_BS, margin: float, cfg: WorldModelConfig):
    """``cfg.copy_margin``'s rule on log-probabilities (..., K, V): the proposed factors (..., K)
    where their log-probability, summed over factors, exceeds that of ``copy_BS``'s token (...) by
    more than ``margin``, else the copy's factors. Copies < 0 (no frame to copy) always keep the
    proposal. Returns (..., K) int32."""
    copy_BSK = factorize(jnp.maximum(copy_BS, 0), cfg)
    keep = (log_prob_gain_over_copy(logp_BSKV, proposed_BSK, copy_BSK) > margin) | (copy_BS < 0)
    return jnp.where(keep[..., None], proposed_BSK, copy_BSK).astype(jnp.int32)


def masked_losses(outputs, batch, mask_BTS, cfg: WorldModelConfig, history_frames=None):
    """Losses and metrics of model ``outputs`` against clean ``batch`` targets over ``mask_BTS``."""
    history_frames = cfg.num_history_frames if history_frames is None else history_frames
    m = mask_BTS.astype(f32)
    count = jnp.maximum(m.sum(), 1.0)
    ce_v, ok_v = factorized_cross_entropy(outputs["video_logits"], batch["video_tokens"], cfg)
    ce_c, ok_c = factorized_cross_entropy(outputs["contact_logits"], batch["contact_tokens"], cfg)
    loss_video = (ce_v * m).sum() / count
    loss_contact = (ce_c * m).sum() / count
    future = (jnp.arange(batch["joints"].shape[1]) >= history_frames).astype(f32)
    sq_BT = jnp.sum((outputs["joints"] - batch["joints"].astype(f32)) ** 2, axis=-1)
    loss_joint = (sq_BT * future[None]).sum() / jnp.maximum(future.sum() * sq_BT.shape[0], 1.0)
    loss = loss_video + cfg.contact_loss_weight * loss_contact + cfg.joint_loss_weight * loss_joint
    return loss, {
        "loss": loss, "loss_video": loss_video, "loss_contact": loss_contact, "loss_joint": loss_joint,
        "acc_video": (ok_v * m).sum() / count, "acc_contact": (ok_c * m).sum() / count,
        "mask_fraction": m.mean(),
    }


def check_batch(cfg: WorldModelConfig, batch) -> None:
    """Raises ValueError when a training batch misses keys or has inconsistent shapes."""
    needed = ("video_tokens", "contact_tokens", "actions", "joints")
    missing = [k for k in needed if k not in batch]
    if missing:
        raise ValueError(f"batch misses {missing}; a batch has {list(needed)}")
    shape = np.shape(batch["video_tokens"])
    if np.shape(batch["contact_tokens"]) != shape:
        raise ValueError(f"contact_tokens shape {np.shape(batch['contact_tokens'])} != video_tokens {shape}")
    check_tokens("video_tokens", batch["video_tokens"], cfg, allow_mask=False)
    check_tokens("contact_tokens", batch["contact_tokens"], cfg, allow_mask=False)


def loss_fn(params, cfg: WorldModelConfig, batch, key, *, train: bool = True, history_frames=None):
    """MaskGIT loss of one batch: returns (loss, metrics) (use ``jax.value_and_grad(has_aux=True)``).

    ``batch``: {"video_tokens": (B,T,S) int, "contact_tokens": (B,T,S) int, "actions": (B,T,A),
    "joints": (B,T,J)}, clean ids in [0, V). ``key`` draws the corruption, the masks and dropout.
    """
    check_batch(cfg, batch)
    check_inputs(cfg, batch["video_tokens"], batch["actions"], batch["joints"])
    history_frames = cfg.num_history_frames if history_frames is None else history_frames
    batch = {k: jnp.asarray(batch[k]) for k in ("video_tokens", "contact_tokens", "actions", "joints")}
    return _loss(params, batch, key, cfg=cfg, train=train, history_frames=history_frames)


@functools.partial(jax.jit, static_argnames=("cfg", "train", "history_frames"))
def _loss(params, batch, key, *, cfg, train, history_frames):
    k_mask, k_dropout = jax.random.split(key)
    inputs_BTS, mask_BTS = corrupt_and_mask(k_mask, cfg, batch["video_tokens"], history_frames)
    x_BTPD = trunk(params, cfg, inputs_BTS, batch["actions"], batch["joints"], train=train, key=k_dropout,
                   history_frames=history_frames, contact_tokens_BTS=batch["contact_tokens"])
    copy = (copy_sources(cfg, inputs_BTS, batch["contact_tokens"], history_frames=history_frames,
                         actions_BTA=batch["actions"]) if cfg.copy_prior else None)
    loss, metrics = masked_losses(heads(params, cfg, x_BTPD, copy), batch, mask_BTS, cfg, history_frames)
    if cfg.step_prior:
        step_loss = step_prior_loss(params, cfg, batch["video_tokens"], batch["actions"])
        loss = loss + cfg.step_prior_weight * step_loss
        metrics = dict(metrics, loss=loss, loss_step_prior=step_loss)
    return loss, metrics


def step_prior_loss(params, cfg: WorldModelConfig, video_BTS, actions_BTA):
    """``step_prior``'s own loss: on every clean triple (t-2, t-1, t), t >= 2, of the batch, the
    cross-entropy of each factor's step from t-1 to t (clipped to -1..1) under the prior's logits
    from frames t-1 and t-2 and the actions, summed over factors, averaged over positions
    (``experiments.step_probe``'s objective)."""
    video_BTS = jnp.asarray(video_BTS, jnp.int32)
    source, prev, target = video_BTS[:, 1:-1], video_BTS[:, :-2], video_BTS[:, 2:]
    feats = step_prior_features(cfg, source, prev, copy_step_actions(actions_BTA)[:, 2:])
    logits = StepPrior(cfg).apply({"params": params["heads"]["video_step_prior"]}, feats)
    step = jnp.clip(factorize(target, cfg) - factorize(source, cfg), -1, 1) + 1
    logp = jax.nn.log_softmax(logits, axis=-1)
    return -jnp.take_along_axis(logp, step[..., None], axis=-1)[..., 0].sum(-1).mean()
