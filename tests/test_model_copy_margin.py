"""``WorldModelConfig.copy_margin``: the decision rule against a NumPy reference, in generate
(cached = uncached, a huge margin copies the last frame) and in the teacher-forced metrics."""

import jax
import numpy as np
import pytest

from chronodreamer_jax import evaluation as ev
from chronodreamer_jax.model import WorldModelConfig, generate, init
from chronodreamer_jax.model.maskgit import factorize, keep_copy_within_margin

CFG = WorldModelConfig.tiny()  # T=4, S=16, V=16^2 as 2 factors of 16


def _reference(logits, proposed, copy, margin, radix):
    """The rule written out per position: log-probabilities summed over factors."""
    logp = logits - np.log(np.exp(logits - logits.max(-1, keepdims=True)).sum(-1, keepdims=True)) \
        - logits.max(-1, keepdims=True)
    out = proposed.copy()
    for idx in np.ndindex(copy.shape):
        if copy[idx] < 0:
            continue
        digits, z = [], int(copy[idx])
        for size in radix:  # the first factor varies fastest (strides 1, V, V^2, ...)
            digits.append(z % size)
            z //= size
        copy_k = np.array(digits)
        gain = sum(logp[idx + (k, proposed[idx + (k,)])] - logp[idx + (k, copy_k[k])] for k in range(len(radix)))
        if not gain > margin:
            out[idx] = copy_k
    return out


def test_keep_copy_within_margin_matches_a_numpy_reference():
    rng = np.random.default_rng(0)
    B, S, K, V = 3, CFG.S, CFG.num_factored_vocabs, CFG.factored_vocab_size
    logits = rng.normal(size=(B, S, K, V)).astype(np.float32) * 2
    proposed = logits.argmax(-1).astype(np.int32)
    logp = jax.nn.log_softmax(logits, axis=-1)  # the rule takes log-probabilities
    copy = rng.integers(0, CFG.vocab_size, (B, S)).astype(np.int32)
    copy[0, :3] = -1  # nothing to copy: the proposal stays
    np.testing.assert_array_equal(np.asarray(factorize(np.arange(CFG.vocab_size), CFG))[37],
                                  [37 % V, 37 // V])  # the factor order the reference assumes
    for margin in (0.0, 0.7, 3.0):
        got = np.asarray(keep_copy_within_margin(logp, proposed, copy, margin, CFG))
        np.testing.assert_array_equal(got, _reference(logits, proposed, copy, margin, [V] * K))
    huge = np.asarray(keep_copy_within_margin(logp, proposed, copy, 1e9, CFG))
    np.testing.assert_array_equal(huge[copy >= 0], np.asarray(factorize(copy, CFG))[copy >= 0])
    np.testing.assert_array_equal(huge[0, :3], proposed[0, :3])
    kept = np.asarray(keep_copy_within_margin(logp, proposed, copy, 0.7, CFG))
    assert 0 < np.mean(np.all(kept == proposed, -1)) < 1  # the middle margin splits the positions


def test_config_rejects_a_bad_margin():
    for bad in (-0.1, float("nan"), float("inf"), "1"):
        with pytest.raises(ValueError, match="copy_margin must be a finite number >= 0"):
            CFG.replace(copy_margin=bad)


def _prompt(B=2, Th=2, seed=3):
    rng = np.random.default_rng(seed)
    return (rng.integers(0, CFG.vocab_size, (B, Th, CFG.S)).astype(np.int32),
            rng.normal(size=(B, Th, CFG.num_joints)).astype(np.float32),
            rng.normal(size=(B, CFG.T, CFG.action_dim)).astype(np.float32))


def test_generate_with_margins_cached_equals_uncached_and_huge_margins_copy():
    """Video margin with draws (temperature 1, random order): cached = uncached and more copies
    than without; huge margins copy the last prompt frame's video and contact tokens."""
    cfg0 = CFG.replace(contact_input=True)
    params = init(jax.random.key(0), cfg0)
    v, j, a = _prompt()
    contact = (v + 3) % cfg0.vocab_size
    kw = dict(num_frames=2, maskgit_steps=2, temperature=1.0, unmask_mode="random", prompt_contact=contact)
    free = generate(params, cfg0, v, j, a, jax.random.key(1), cached=True, return_logits=True, **kw)
    # A margin inside the range of the free run's first-frame margins splits its decisions.
    logits = np.asarray(free["video_logits"][:, 0], np.float64)
    logp = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
    pick = lambda f: np.take_along_axis(logp, f[..., None], -1)[..., 0].sum(-1)  # noqa: E731
    gains = pick(np.asarray(factorize(free["video_tokens"][:, 0], cfg0))) - pick(np.asarray(factorize(v[:, -1], cfg0)))
    cfg = cfg0.replace(copy_margin=float(np.median(gains)))
    plain = generate(params, cfg, v, j, a, jax.random.key(1), cached=False, **kw)
    cached = generate(params, cfg, v, j, a, jax.random.key(1), cached=True, **kw)
    for name in ("video_tokens", "contact_tokens"):
        np.testing.assert_array_equal(np.asarray(cached[name]), np.asarray(plain[name]))
    copied = np.asarray(plain["video_tokens"][:, 0]) == v[:, -1]
    assert copied.mean() > (np.asarray(free["video_tokens"][:, 0]) == v[:, -1]).mean() and not copied.all()
    huge = generate(params, cfg0.replace(copy_margin=1e9, contact_copy_margin=1e9), v, j, a, jax.random.key(1),
                    cached=True, **kw)
    np.testing.assert_array_equal(np.asarray(huge["video_tokens"]), np.repeat(v[:, -1:], 2, axis=1))
    np.testing.assert_array_equal(np.asarray(huge["contact_tokens"]), np.repeat(contact[:, -1:], 2, axis=1))
    assert not np.array_equal(np.asarray(free["contact_tokens"]), np.repeat(contact[:, -1:], 2, axis=1))


def test_next_frame_metrics_count_the_margin_decision():
    """``video_correct`` at margin b equals experiments.copy_margin's accuracy at b (one rule, two
    implementations); ``video_argmax_correct`` is the b = 0 argmax either way."""
    from experiments import copy_margin as cm
    from tests.test_evaluation import copy_heavy_batch, margins_of_every_future_frame

    params = init(jax.random.key(0), CFG)
    batch = copy_heavy_batch(CFG, 4)
    margin, model_ok, copy_ok = margins_of_every_future_frame(params, CFG, batch)
    b = float(np.median(margin))
    want = cm.accuracy_at_margins(margin, model_ok, copy_ok, [b])[0]["accuracy"] * margin.size
    plain = jax.device_get(ev.next_frame_metrics(params, CFG, batch))
    at_b = jax.device_get(ev.next_frame_metrics(params, CFG.replace(copy_margin=b), batch))
    assert at_b["video_correct"] == pytest.approx(want) and at_b["video_correct"] != plain["video_correct"]
    assert at_b["video_argmax_correct"] == plain["video_argmax_correct"] == plain["video_correct"]
    assert at_b["video_copy_correct"] == plain["video_copy_correct"] and at_b["video_nll"] == plain["video_nll"]


def test_contact_margin_in_the_teacher_forced_metrics_is_the_copy_known_baseline_when_huge():
    cfg = CFG.replace(contact_input=True)
    params = init(jax.random.key(0), cfg)
    huge = cfg.replace(contact_copy_margin=1e9)
    rng = np.random.default_rng(5)
    B, T = 2, cfg.T
    batch = {"video_tokens": rng.integers(0, cfg.vocab_size, (B, T, cfg.S)).astype(np.int32),
             "contact_tokens": rng.integers(0, 4, (B, T, cfg.S)).astype(np.int32),
             "actions": rng.normal(size=(B, T, 3)).astype(np.float32),
             "joints": rng.normal(size=(B, T, cfg.num_joints)).astype(np.float32)}
    plain = jax.device_get(ev.next_frame_metrics(params, cfg, batch))
    copied = jax.device_get(ev.next_frame_metrics(params, huge, batch))
    assert copied["contact_correct"] == copied["contact_copy_known_correct"] != plain["contact_correct"]
    assert copied["video_correct"] == plain["video_correct"]
