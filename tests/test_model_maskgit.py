"""MaskGIT objective: masking statistics, corruption, losses only over masked positions, overfitting."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from chronodreamer_jax.model import WorldModelConfig, apply, corrupt_and_mask, init, loss_fn, mask_probabilities
from chronodreamer_jax.model import maskgit

CFG = WorldModelConfig.tiny()  # T=4, S=16, V=16^2, T_h=2


def _batch(cfg, B=2, seed=0):
    rng = np.random.default_rng(seed)
    return {
        "video_tokens": rng.integers(0, cfg.vocab_size, (B, cfg.T, cfg.S)).astype(np.int32),
        "contact_tokens": rng.integers(0, cfg.vocab_size, (B, cfg.T, cfg.S)).astype(np.int32),
        "actions": rng.normal(size=(B, cfg.T, cfg.action_dim)).astype(np.float32),
        "joints": rng.normal(size=(B, cfg.T, cfg.num_joints)).astype(np.float32),
    }


@pytest.fixture(scope="module")
def params():
    return init(jax.random.key(0), CFG)


def test_case1_mask_probabilities_follow_cosine_schedule():
    cfg = WorldModelConfig.tiny(T=8, num_history_frames=3, non_mlm_prob=0.0)
    p_BT, case2 = jax.jit(lambda k: mask_probabilities(k, cfg, 40000, 8, 3))(jax.random.key(1))
    p_BT = np.asarray(p_BT)
    assert not np.asarray(case2).any()
    np.testing.assert_array_equal(p_BT[:, 0], 0.0)  # frame 0 is never masked
    assert abs(p_BT[:, 1:].mean() - 2 / math.pi) < 0.005  # E[cos(pi u / 2)] = 2/pi
    # p = cos(pi u / 2) with u uniform: P(p <= c) = 1 - (2/pi) arccos(c).
    for c in (0.25, 0.5, 0.9):
        assert abs((p_BT[:, 1:] <= c).mean() - (1 - 2 / math.pi * math.acos(c))) < 0.01
    # Per-frame draws are independent across frames.
    assert abs(np.corrcoef(p_BT[:, 1], p_BT[:, 2])[0, 1]) < 0.03


def test_case2_mask_probabilities_rise_after_boundary():
    cfg = WorldModelConfig.tiny(T=8, num_history_frames=3, non_mlm_prob=1.0)
    p_BT, case2 = jax.jit(lambda k: mask_probabilities(k, cfg, 20000, 8, 3))(jax.random.key(2))
    p_BT = np.asarray(p_BT)
    assert np.asarray(case2).all()
    masked_frames = p_BT > 0
    t_star = masked_frames.argmax(axis=1)
    assert t_star.min() == 3 and t_star.max() == 7  # t* ~ U{T_h, ..., T-1}
    counts = np.bincount(t_star, minlength=8)[3:]
    assert np.all(np.abs(counts / len(t_star) - 0.2) < 0.02)
    for b in range(200):
        row = p_BT[b]
        assert np.all(row[: t_star[b]] == 0) and np.all(row[t_star[b]:] > 0)
        assert np.all(np.diff(row[t_star[b]:]) > 0)  # increasing with t
        if t_star[b] < 7:
            assert math.isclose(row[-1], 1.0, rel_tol=1e-6)
    # The mix of the two cases follows rho_non_mlm.
    _, case2 = mask_probabilities(jax.random.key(3), CFG, 20000, CFG.T, 2)
    assert abs(float(np.mean(case2)) - CFG.non_mlm_prob) < 0.015


def test_next_frame_case_masks_whole_frames_after_the_boundary():
    """next_frame_prob: that share of samples has clean frames < t* and fully masked frames >= t*
    (t* ~ U{T_h..T-1}); the others keep the paper's draws exactly (the case has its own key)."""
    base = WorldModelConfig.tiny(T=8, num_history_frames=3, max_corruption_rate=0.0)
    cfg = base.replace(next_frame_prob=0.3)
    p_base, _ = mask_probabilities(jax.random.key(6), base, 20000, 8, 3)
    p_BT, _ = mask_probabilities(jax.random.key(6), cfg, 20000, 8, 3)
    p_base, p_BT = np.asarray(p_base), np.asarray(p_BT)
    changed = np.any(p_BT != p_base, axis=1)
    assert abs(changed.mean() - 0.3) < 0.02
    np.testing.assert_array_equal(p_BT[~changed], p_base[~changed])
    rows = p_BT[changed]
    assert set(np.unique(rows)) == {0.0, 1.0}  # whole frames, masked or clean
    assert np.all(np.diff(rows, axis=1) >= 0) and not rows[:, :3].any() and rows[:, -1].all()
    t_star = rows.argmax(1)
    assert t_star.min() == 3 and t_star.max() == 7
    assert np.all(np.abs(np.bincount(t_star, minlength=8)[3:] / len(t_star) - 0.2) < 0.03)
    tokens = np.random.default_rng(0).integers(0, cfg.vocab_size, (2000, cfg.T, cfg.S)).astype(np.int32)
    inputs, mask = jax.jit(lambda k, t: corrupt_and_mask(k, cfg.replace(next_frame_prob=1.0), t))(
        jax.random.key(4), tokens)
    per_frame = np.asarray(mask).mean(-1)  # (B, T): 0 or 1 only
    assert set(np.unique(per_frame)) == {0.0, 1.0} and not per_frame[:, :3].any() and per_frame[:, -1].all()
    np.testing.assert_array_equal(np.asarray(inputs)[~np.asarray(mask)], tokens[~np.asarray(mask)])


def test_corrupt_and_mask_realizes_the_probabilities():
    cfg = WorldModelConfig.tiny(non_mlm_prob=0.0, max_corruption_rate=0.0)
    tokens = np.random.default_rng(0).integers(0, cfg.vocab_size, (4000, cfg.T, cfg.S)).astype(np.int32)
    inputs, mask = jax.jit(lambda k, t: corrupt_and_mask(k, cfg, t))(jax.random.key(4), tokens)
    inputs, mask = np.asarray(inputs), np.asarray(mask)
    np.testing.assert_array_equal(inputs[mask], cfg.mask_id)
    np.testing.assert_array_equal(inputs[~mask], tokens[~mask])  # no corruption at r = 0
    assert not mask[:, 0].any()
    assert abs(mask[:, 1:].mean() - 2 / math.pi) < 0.01
    # Positions of one frame share the frame's probability: per-frame mask fractions vary widely.
    assert mask[:, 1:].mean(-1).std() > 0.2


def test_random_corruption_rate_per_factor():
    cfg = CFG
    tokens = np.random.default_rng(1).integers(0, cfg.vocab_size, (500, cfg.T, cfg.S)).astype(np.int32)
    out = np.asarray(jax.jit(lambda k, t: maskgit.corrupt_tokens(k, cfg, t, 0.3))(jax.random.key(5), tokens))
    fac = lambda z: np.stack([z % cfg.factored_vocab_size, z // cfg.factored_vocab_size], -1)  # noqa: E731
    f_in, f_out = fac(tokens), fac(out)
    changed = (f_in != f_out).mean(axis=(0, 1, 2))  # per factor
    expected = 0.3 * (1 - 1 / cfg.factored_vocab_size)  # a redraw can pick the same id
    np.testing.assert_allclose(changed, expected, atol=0.01)
    assert out.min() >= 0 and out.max() < cfg.vocab_size
    # With masking off, corrupt_and_mask changes at most r * u of the factors (u ~ U(0,1) per batch).
    cfg0 = CFG.replace(non_mlm_prob=1.0)
    fracs = []
    cm = jax.jit(lambda k: corrupt_and_mask(k, cfg0, tokens[:50]))
    for i in range(20):
        inputs, mask = cm(jax.random.key(100 + i))
        keep = ~np.asarray(mask)
        fracs.append((fac(np.asarray(inputs))[keep] != fac(tokens[:50])[keep]).mean())
    assert max(fracs) <= cfg0.max_corruption_rate + 0.02 and np.std(fracs) > 0.01


def test_losses_count_only_masked_positions():
    cfg = CFG
    rng = np.random.default_rng(2)
    B, T, S, K, V = 2, cfg.T, cfg.S, cfg.num_factored_vocabs, cfg.factored_vocab_size
    batch = _batch(cfg, B, seed=3)
    outputs = {"video_logits": rng.normal(size=(B, T, S, K, V)).astype(np.float32),
               "contact_logits": rng.normal(size=(B, T, S, K, V)).astype(np.float32),
               "joints": rng.normal(size=(B, T, cfg.num_joints)).astype(np.float32)}
    mask = rng.random((B, T, S)) < 0.3
    loss, m = maskgit.masked_losses(outputs, batch, mask, cfg)

    def ce(logits, targets):
        f = np.stack([targets % V, targets // V], -1)
        logp = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
        return -np.take_along_axis(logp, f[..., None], -1)[..., 0].sum(-1)

    lv = ce(outputs["video_logits"], batch["video_tokens"])[mask].mean()
    lc = ce(outputs["contact_logits"], batch["contact_tokens"])[mask].mean()
    lj = ((outputs["joints"] - batch["joints"]) ** 2).sum(-1)[:, cfg.num_history_frames:].mean()
    np.testing.assert_allclose(float(m["loss_video"]), lv, rtol=1e-5)
    np.testing.assert_allclose(float(m["loss_contact"]), lc, rtol=1e-5)
    np.testing.assert_allclose(float(m["loss_joint"]), lj, rtol=1e-5)
    np.testing.assert_allclose(float(loss), lv + 2.0 * lc + 1.0 * lj, rtol=1e-5)

    # Logits at unmasked positions and joints of history frames do not matter at all ...
    changed = {k: v.copy() for k, v in outputs.items()}
    changed["video_logits"][~mask] = rng.normal(size=changed["video_logits"][~mask].shape) * 5
    changed["contact_logits"][~mask] = 0.0
    changed["joints"][:, : cfg.num_history_frames] += 10.0
    loss2, _ = maskgit.masked_losses(changed, batch, mask, cfg)
    assert float(loss2) == float(loss)
    # ... while a masked position does.
    b, t, s = (idx[0] for idx in mask.nonzero())
    changed["video_logits"][b, t, s, 0, 0] += 3.0
    assert float(maskgit.masked_losses(changed, batch, mask, cfg)[0]) != float(loss)


def test_masked_accuracy_needs_every_factor():
    cfg = CFG
    B, T, S, K, V = 1, cfg.T, cfg.S, cfg.num_factored_vocabs, cfg.factored_vocab_size
    batch = _batch(cfg, B, seed=4)
    f = np.asarray(maskgit.factorize(batch["video_tokens"], cfg))
    logits = np.zeros((B, T, S, K, V), np.float32)
    np.put_along_axis(logits, f[..., None], 5.0, axis=-1)  # every factor right
    logits[0, 1, :8, 1] = 0.0
    logits[0, 1, :8, 1, (f[0, 1, :8, 1] + 1) % V] = 5.0  # factor 1 wrong on 8 positions of frame 1
    outputs = {"video_logits": logits, "contact_logits": logits, "joints": np.zeros((B, T, cfg.num_joints))}
    mask = np.zeros((B, T, S), bool)
    mask[0, 1] = True  # 16 masked positions, 8 of them wrong
    _, m = maskgit.masked_losses(outputs, dict(batch, contact_tokens=batch["video_tokens"]), mask, cfg)
    assert math.isclose(float(m["acc_video"]), 0.5) and math.isclose(float(m["acc_contact"]), 0.5)


def test_loss_fn_metrics_and_bad_batches(params):
    batch = _batch(CFG)
    loss, m = loss_fn(params, CFG, batch, jax.random.key(0))
    assert set(m) >= {"loss", "loss_video", "loss_contact", "loss_joint", "acc_video", "acc_contact"}
    assert np.isfinite(float(loss)) and float(m["loss"]) == float(loss)
    # An untrained model is near uniform: CE ~ K log V_f per masked token.
    assert abs(float(m["loss_video"]) - 2 * math.log(16)) < 1.5
    # Future joints in the batch are targets only: they change the loss but not the predictions.
    b2 = dict(batch, joints=batch["joints"].copy())
    b2["joints"][:, CFG.num_history_frames:] += 1.0
    _, m2 = loss_fn(params, CFG, b2, jax.random.key(0))
    assert float(m2["loss_video"]) == float(m["loss_video"]) and float(m2["loss_joint"]) != float(m["loss_joint"])
    with pytest.raises(ValueError, match="misses"):
        loss_fn(params, CFG, {k: v for k, v in batch.items() if k != "contact_tokens"}, jax.random.key(0))
    with pytest.raises(ValueError, match="ids must lie"):
        loss_fn(params, CFG, dict(batch, video_tokens=np.full_like(batch["video_tokens"], CFG.mask_id)),
                jax.random.key(0))
    with pytest.raises(ValueError, match="contact_tokens"):
        loss_fn(params, CFG, dict(batch, contact_tokens=batch["contact_tokens"][:, :2]), jax.random.key(0))


def test_dropout_needs_a_key(params):
    cfg = CFG.replace(dropout=0.1)
    b = _batch(cfg)
    with pytest.raises(ValueError, match="key"):
        apply(params, cfg, b["video_tokens"], b["actions"], b["joints"], train=True)


def test_tiny_model_overfits_a_fixed_batch(params):
    """AdamW on one fixed batch: the MaskGIT loss falls by more than 90% in 200 steps on the CPU."""
    batch = {k: jnp.asarray(v) for k, v in _batch(CFG, B=2, seed=7).items()}
    opt = optax.adamw(3e-3, weight_decay=0.0)

    @jax.jit
    def train(p, s, key):
        def step(carry, k):
            p, s = carry
            (loss, _), g = jax.value_and_grad(maskgit._loss, has_aux=True)(
                p, batch, k, cfg=CFG, train=True, history_frames=CFG.num_history_frames)
            updates, s = opt.update(g, s, p)
            return (optax.apply_updates(p, updates), s), loss
        (p, s), losses = jax.lax.scan(step, (p, s), jax.random.split(key, 200))
        return p, s, losses

    _, _, losses = train(params, opt.init(params), jax.random.key(0))
    losses = np.asarray(losses)
    first, last = losses[:10].mean(), losses[-20:].mean()
    print(f"overfit: loss {first:.3f} -> {last:.3f}")
    assert np.all(np.isfinite(losses))
    assert last < 0.1 * first
