"""``contact_input``: history contact tokens as a model input (embedding, no leak, generate, errors)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from chronodreamer_jax.model import WorldModelConfig, apply, generate, init, loss_fn
from chronodreamer_jax.model import transformer as tr

CFG = WorldModelConfig.tiny(contact_input=True)  # T=4, S=16, V=16^2, T_h=2, fp32
TH = CFG.num_history_frames


def _random_contact_tables(params, seed=1):
    """Init leaves the contact tables at zero (the model starts contact-blind); tests need them live."""
    e = dict(params["embed"])
    k1, k2 = jax.random.split(jax.random.key(seed))
    e["contact_factor_embed"] = jax.random.normal(k1, e["contact_factor_embed"].shape)
    e["unknown_contact_embed"] = jax.random.normal(k2, e["unknown_contact_embed"].shape)
    return dict(params, embed=e)


@pytest.fixture(scope="module")
def params():
    return _random_contact_tables(init(jax.random.key(0), CFG))


def _inputs(B=2, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.integers(0, CFG.vocab_size, (B, CFG.T, CFG.S)).astype(np.int32),
            rng.normal(size=(B, CFG.T, CFG.action_dim)).astype(np.float32),
            rng.normal(size=(B, CFG.T, CFG.num_joints)).astype(np.float32),
            rng.integers(0, CFG.vocab_size, (B, CFG.T, CFG.S)).astype(np.int32))


def test_init_zeroes_the_contact_tables_so_contact_starts_without_effect():
    p = init(jax.random.key(0), CFG)
    assert not np.any(np.asarray(p["embed"]["contact_factor_embed"]))
    assert not np.any(np.asarray(p["embed"]["unknown_contact_embed"]))
    v, a, j, c = _inputs()
    out1 = apply(p, CFG, v, a, j, contact_tokens=c)
    out2 = apply(p, CFG, v, a, j, contact_tokens=np.zeros_like(c))
    for k in out1:
        np.testing.assert_array_equal(np.asarray(out1[k]), np.asarray(out2[k]))


def test_embedding_adds_history_contact_and_unknown_for_future_frames(params):
    v, a, j, c = _inputs(B=1)
    v[0, 0, 0], c[0, 0, 0] = CFG.mask_id, 2 * 16 + 7  # a masked video token still gets its history contact
    x = np.asarray(tr.embed(params, CFG, v, a, j, contact_tokens_BTS=c))
    no_contact = CFG.replace(contact_input=False)
    e = params["embed"]
    base = np.asarray(tr.embed({k: v_ for k, v_ in params.items()}, no_contact, v, a, j))
    tables = np.asarray(e["contact_factor_embed"])
    np.testing.assert_allclose(x[0, 0, 1] - base[0, 0, 1], tables[0, 7] + tables[1, 2], atol=1e-5)
    for t in range(TH, CFG.T):  # future frames: the unknown-contact vector, whatever the tokens
        np.testing.assert_allclose(x[0, t, 1:] - base[0, t, 1:],
                                   np.broadcast_to(np.asarray(e["unknown_contact_embed"]), (CFG.S, CFG.d_model)),
                                   atol=1e-5)
    np.testing.assert_array_equal(x[:, :, 0], base[:, :, 0])  # control tokens untouched


def test_future_contact_never_reaches_the_outputs_and_history_contact_does(params):
    v, a, j, c = _inputs()
    out = apply(params, CFG, v, a, j, contact_tokens=c)
    c_future = c.copy()
    c_future[:, TH:] = (c_future[:, TH:] + 17) % CFG.vocab_size
    out_future = apply(params, CFG, v, a, j, contact_tokens=c_future)
    for k in out:
        np.testing.assert_array_equal(np.asarray(out[k]), np.asarray(out_future[k]))
    c_hist = c.copy()
    c_hist[:, TH - 1] = (c_hist[:, TH - 1] + 17) % CFG.vocab_size
    out_hist = apply(params, CFG, v, a, j, contact_tokens=c_hist)
    assert not np.allclose(np.asarray(out["contact_logits"][:, TH]), np.asarray(out_hist["contact_logits"][:, TH]))


def test_loss_reads_the_batch_contact_tokens(params):
    v, a, j, c = _inputs()
    batch = {"video_tokens": v, "contact_tokens": c, "actions": a, "joints": j}
    l1, _ = loss_fn(params, CFG, batch, jax.random.key(3), train=False)
    c2 = c.copy()
    c2[:, :TH] = (c2[:, :TH] + 5) % CFG.vocab_size
    l2, _ = loss_fn(params, CFG, dict(batch, contact_tokens=c2), jax.random.key(3), train=False)
    assert np.isfinite(float(l1)) and float(l1) != float(l2)


def test_generate_cached_equals_uncached_and_uses_the_prompt_contact(params):
    v, a, j, c = _inputs(seed=4)
    kw = dict(num_frames=CFG.T - TH, maskgit_steps=2, temperature=1.0, return_logits=True)
    args = (params, CFG, v[:, :TH], j[:, :TH], a, jax.random.key(7))
    plain = generate(*args, cached=False, prompt_contact=c[:, :TH], **kw)
    cached = generate(*args, cached=True, prompt_contact=c[:, :TH], **kw)
    np.testing.assert_array_equal(np.asarray(cached["contact_tokens"]), np.asarray(plain["contact_tokens"]))
    np.testing.assert_allclose(np.asarray(cached["contact_logits"]), np.asarray(plain["contact_logits"]), atol=1e-4)
    other = generate(*args, cached=True, prompt_contact=(c[:, :TH] + 9) % CFG.vocab_size, **kw)
    assert not np.allclose(np.asarray(other["contact_logits"]), np.asarray(cached["contact_logits"]))


def test_missing_or_bad_contact_tokens_raise(params):
    v, a, j, c = _inputs()
    with pytest.raises(ValueError, match="contact_input=True"):
        apply(params, CFG, v, a, j)
    with pytest.raises(ValueError, match="shape"):
        apply(params, CFG, v, a, j, contact_tokens=c[:, :1])
    with pytest.raises(ValueError, match="prompt_contact"):
        generate(params, CFG, v[:, :TH], j[:, :TH], a, jax.random.key(0), num_frames=CFG.T - TH)
    with pytest.raises(ValueError, match="prompt_contact"):
        generate(params, CFG, v[:, :TH], j[:, :TH], a, jax.random.key(0), num_frames=CFG.T - TH,
                 prompt_contact=c[:, :1])
    bad = c.copy()
    bad[0, 0, 0] = CFG.vocab_size + 3
    with pytest.raises(ValueError):
        apply(params, CFG, v, a, j, contact_tokens=bad)


def test_a_model_without_contact_input_ignores_contact_tokens():
    cfg = WorldModelConfig.tiny()
    p = init(jax.random.key(0), cfg)
    assert "contact_factor_embed" not in p["embed"]
    v, a, j, c = _inputs()
    np.testing.assert_array_equal(np.asarray(apply(p, cfg, v, a, j)["video_logits"]),
                                  np.asarray(apply(p, cfg, v, a, j, contact_tokens=c)["video_logits"]))
