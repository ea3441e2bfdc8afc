"""``copy_prior``: a gated logit bias towards the latest visible token at the same position."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from chronodreamer_jax.model import WorldModelConfig, apply, generate, init, loss_fn
from chronodreamer_jax.model import transformer as tr

CFG = WorldModelConfig.tiny(copy_prior=True, contact_input=True, T=6, num_history_frames=3)  # S=16, V=16^2
TH = CFG.num_history_frames
K, VF = CFG.num_factored_vocabs, CFG.factored_vocab_size


def _inputs(B=2, seed=0, mask_rate=0.4, cfg=CFG):
    """Random (video with a share masked, actions, joints, contact) inputs of ``cfg``'s shapes."""
    rng = np.random.default_rng(seed)
    v = rng.integers(0, cfg.vocab_size, (B, cfg.T, cfg.S)).astype(np.int32)
    v[rng.random(v.shape) < mask_rate] = cfg.mask_id
    return (v, rng.normal(size=(B, cfg.T, cfg.action_dim)).astype(np.float32),
            rng.normal(size=(B, cfg.T, cfg.num_joints)).astype(np.float32),
            rng.integers(0, cfg.vocab_size, (B, cfg.T, cfg.S)).astype(np.int32))


def _live_gates(params, seed=1):
    """Init gives constant gates (zero kernel); tests need gates that depend on the hidden state."""
    h = dict(params["heads"])
    for i, name in enumerate(("video_copy_gate", "contact_copy_gate")):
        k = jax.random.key(seed + i)
        h[name] = {"kernel": jax.random.normal(k, h[name]["kernel"].shape), "bias": h[name]["bias"] + 2.0}
    return dict(params, heads=h)


@pytest.fixture(scope="module")
def params():
    return _live_gates(init(jax.random.key(0), CFG))


def _numpy_copy_sources(v, c, prev=None):
    B, T, S = v.shape
    video, contact = np.full_like(v, -1), np.full_like(v, -1)
    for b in range(B):
        for s in range(S):
            for t in range(T):
                for tp in range(t - 1, -1, -1):  # latest earlier frame where the token is visible
                    if v[b, tp, s] != CFG.mask_id:
                        video[b, t, s] = v[b, tp, s]
                        break
                else:
                    if prev is not None and prev[b, s] != CFG.mask_id:
                        video[b, t, s] = prev[b, s]
                src = min(t, TH) - 1
                if src >= 0:
                    contact[b, t, s] = c[b, src, s]
    return video, contact


def test_copy_sources_match_a_numpy_reference():
    v, _, _, c = _inputs(seed=3, mask_rate=0.5)
    got = tr.copy_sources(CFG, v, c, history_frames=TH)
    video, contact = _numpy_copy_sources(v, c)
    np.testing.assert_array_equal(np.asarray(got["video"]), video)
    np.testing.assert_array_equal(np.asarray(got["contact"]), contact)
    assert np.all(np.asarray(got["video"])[:, 0] == -1)  # frame 0 has nothing before it
    prev = np.random.default_rng(5).integers(0, CFG.vocab_size, (v.shape[0], CFG.S)).astype(np.int32)
    got = tr.copy_sources(CFG, v, c, history_frames=TH, prev_video_BS=prev)
    np.testing.assert_array_equal(np.asarray(got["video"]), _numpy_copy_sources(v, c, prev)[0])


def test_the_bias_is_the_gate_on_the_source_factors_and_nothing_else(params):
    v, a, j, c = _inputs(B=1)
    out = apply(params, CFG, v, a, j, contact_tokens=c)
    x = tr.trunk(params, CFG, v, a, j, contact_tokens_BTS=c)
    no_copy = tr.heads(params, CFG.replace(copy_prior=False), x)
    # The gate by hand: Dense of the final-LayerNorm hidden state of each video position.
    hp = params["heads"]
    h = np.asarray(x, np.float64)[:, :, 1:]
    h = (h - h.mean(-1, keepdims=True)) / np.sqrt(h.var(-1, keepdims=True) + 1e-6)
    h = h * np.asarray(hp["final_norm"]["scale"]) + np.asarray(hp["final_norm"]["bias"])
    video_src, contact_src = _numpy_copy_sources(v, c)
    for name, src, key in (("video_copy_gate", video_src, "video_logits"),
                           ("contact_copy_gate", contact_src, "contact_logits")):
        gate = h @ np.asarray(hp[name]["kernel"]) + np.asarray(hp[name]["bias"])  # (B,T,S,K)
        want = np.zeros((*src.shape, K, VF))
        for idx in np.ndindex(*src.shape):
            if src[idx] >= 0:
                for k in range(K):
                    want[idx + (k, (src[idx] // VF**k) % VF)] = gate[idx + (k,)]
        np.testing.assert_allclose(np.asarray(out[key]) - np.asarray(no_copy[key]), want, atol=2e-4)
    np.testing.assert_allclose(np.asarray(out["joints"]), np.asarray(no_copy["joints"]), atol=1e-5)


def test_init_gate_zero_gives_the_model_without_the_prior():
    p = init(jax.random.key(0), CFG)
    assert not np.any(np.asarray(p["heads"]["video_copy_gate"]["kernel"]))
    assert not np.any(np.asarray(p["heads"]["video_copy_gate"]["bias"]))
    v, a, j, c = _inputs()
    plain = CFG.replace(copy_prior=False)
    p_plain = dict(p, heads={k: w for k, w in p["heads"].items() if "copy_gate" not in k})
    out, ref = apply(p, CFG, v, a, j, contact_tokens=c), apply(p_plain, plain, v, a, j, contact_tokens=c)
    for k in out:
        np.testing.assert_array_equal(np.asarray(out[k]), np.asarray(ref[k]))
    warm = init(jax.random.key(0), CFG.replace(copy_gate_init=2.5))
    np.testing.assert_array_equal(np.asarray(warm["heads"]["video_copy_gate"]["bias"]), [2.5, 2.5])


def test_the_prior_keeps_the_model_causal(params):
    v, a, j, c = _inputs(mask_rate=0.0)
    out = apply(params, CFG, v, a, j, contact_tokens=c)
    t = TH + 1
    v2 = v.copy()
    v2[:, t:] = (v2[:, t:] + 11) % CFG.vocab_size  # frame t and later change
    out2 = apply(params, CFG, v2, a, j, contact_tokens=c)
    for key in ("video_logits", "contact_logits"):
        np.testing.assert_array_equal(np.asarray(out[key][:, :t]), np.asarray(out2[key][:, :t]))
    assert not np.allclose(np.asarray(out["video_logits"][:, t + 1]), np.asarray(out2["video_logits"][:, t + 1]))


def test_a_large_gate_makes_generation_copy_the_last_prompt_frame():
    cfg = CFG.replace(copy_gate_init=50.0)
    p = init(jax.random.key(0), cfg)
    v, a, j, c = _inputs(mask_rate=0.0)
    out = generate(p, cfg, v[:, :TH], j[:, :TH], a, jax.random.key(2), num_frames=CFG.T - TH, maskgit_steps=2,
                   prompt_contact=c[:, :TH])
    for t in range(CFG.T - TH):
        np.testing.assert_array_equal(np.asarray(out["video_tokens"][:, t]), v[:, TH - 1])
        np.testing.assert_array_equal(np.asarray(out["contact_tokens"][:, t]), c[:, TH - 1])


def test_generate_cached_equals_uncached(params):
    assert_cached_generate_equals_uncached(params, CFG)


def assert_cached_generate_equals_uncached(params, cfg):
    th = cfg.num_history_frames
    v, a, j, c = _inputs(seed=4, mask_rate=0.0, cfg=cfg)
    kw = dict(num_frames=cfg.T - th, maskgit_steps=3, temperature=1.0, return_logits=True, prompt_contact=c[:, :th])
    args = (params, cfg, v[:, :th], j[:, :th], a, jax.random.key(7))
    plain, cached = generate(*args, cached=False, **kw), generate(*args, cached=True, **kw)
    for key in ("video_tokens", "contact_tokens"):
        np.testing.assert_array_equal(np.asarray(cached[key]), np.asarray(plain[key]))
    for key in ("video_logits", "contact_logits"):
        np.testing.assert_allclose(np.asarray(cached[key]), np.asarray(plain[key]), atol=1e-4)


def test_the_gates_are_trained(params):
    v, a, j, c = _inputs(mask_rate=0.0)
    batch = {"video_tokens": v, "contact_tokens": c, "actions": a, "joints": j}
    grads = jax.grad(lambda p: loss_fn(p, CFG, batch, jax.random.key(3), train=False)[0])(params)
    for name in ("video_copy_gate", "contact_copy_gate"):
        g = np.asarray(grads["heads"][name]["bias"])
        assert np.all(np.isfinite(g)) and np.any(g != 0)


def test_missing_copy_sources_raise(params):
    x = jnp.zeros((1, 1, CFG.P, CFG.d_model))
    with pytest.raises(ValueError, match="copy_prior=True"):
        tr.heads(params, CFG, x)
    with pytest.raises(ValueError, match="contact tokens"):
        tr.copy_sources(CFG, np.zeros((1, CFG.T, CFG.S), np.int32), None)
    video_only = WorldModelConfig.tiny(copy_prior=True)  # no contact input: only the video prior
    p = init(jax.random.key(0), video_only)
    assert "contact_copy_gate" not in p["heads"] and "video_copy_gate" in p["heads"]
    assert set(tr.copy_sources(video_only, np.zeros((1, 4, 16), np.int32))) == {"video"}


# ----------------------------------------------------------------------------- copy_neighbours
NCFG = CFG.replace(copy_neighbours=True)


def _live_neighbour_gates(params, seed=7):
    h = dict(params["heads"])
    g = h["video_neighbour_gate"]
    h["video_neighbour_gate"] = {"kernel": jax.random.normal(jax.random.key(seed), g["kernel"].shape),
                                 "bias": g["bias"] + 1.0}
    return dict(params, heads=h)


def test_grid_neighbours_match_a_numpy_reference():
    rng = np.random.default_rng(0)
    ids = rng.integers(-1, 50, (2, 3, CFG.S)).astype(np.int32)
    got = np.asarray(tr.grid_neighbours(ids, CFG))
    side = 4
    for b, t, y, x in np.ndindex(2, 3, side, side):
        for c, (dy, dx) in enumerate(tr.GRID_NEIGHBOURS):
            yy, xx = y + dy, x + dx
            want = ids[b, t, yy * side + xx] if 0 <= yy < side and 0 <= xx < side else -1
            assert got[b, t, y * side + x, c] == want


def test_neighbour_gates_start_at_zero_and_change_nothing():
    p = init(jax.random.key(0), NCFG)
    assert not np.any(np.asarray(p["heads"]["video_neighbour_gate"]["kernel"]))
    v, a, j, c = _inputs()
    p_plain = dict(p, heads={k: w for k, w in p["heads"].items() if k != "video_neighbour_gate"})
    out, ref = apply(p, NCFG, v, a, j, contact_tokens=c), apply(p_plain, CFG, v, a, j, contact_tokens=c)
    for k in out:
        np.testing.assert_array_equal(np.asarray(out[k]), np.asarray(ref[k]))


def test_neighbour_bias_against_a_numpy_reference(params):
    p = _live_neighbour_gates(dict(params, heads=dict(params["heads"], video_neighbour_gate=init(
        jax.random.key(0), NCFG)["heads"]["video_neighbour_gate"])))
    v, a, j, c = _inputs(B=1)
    x = tr.trunk(p, NCFG, v, a, j, contact_tokens_BTS=c)
    src = tr.copy_sources(NCFG, v, c)
    with_n = tr.heads(p, NCFG, x, src)["video_logits"]
    without = tr.heads(p, CFG, x, {k: w for k, w in src.items() if k != "video_neighbours"})["video_logits"]
    hp = p["heads"]
    h = np.asarray(x, np.float64)[:, :, 1:]
    h = (h - h.mean(-1, keepdims=True)) / np.sqrt(h.var(-1, keepdims=True) + 1e-6)
    h = h * np.asarray(hp["final_norm"]["scale"]) + np.asarray(hp["final_norm"]["bias"])
    gate = (h @ np.asarray(hp["video_neighbour_gate"]["kernel"]) + np.asarray(hp["video_neighbour_gate"]["bias"]))
    gate = gate.reshape(*gate.shape[:-1], 8, K)
    nb = np.asarray(src["video_neighbours"])
    want = np.zeros(np.shape(with_n))
    for idx in np.ndindex(*nb.shape):
        if nb[idx] >= 0:
            for k in range(K):
                want[idx[:-1] + (k, (nb[idx] // VF**k) % VF)] += gate[idx + (k,)]
    np.testing.assert_allclose(np.asarray(with_n) - np.asarray(without), want, atol=3e-4)


def test_neighbour_prior_is_causal_and_cached_equals_uncached(params):
    p = _live_neighbour_gates(dict(params, heads=dict(params["heads"], video_neighbour_gate=init(
        jax.random.key(0), NCFG)["heads"]["video_neighbour_gate"])))
    v, a, j, c = _inputs(seed=4, mask_rate=0.0)
    t = TH + 1
    v2 = v.copy()
    v2[:, t:] = (v2[:, t:] + 11) % CFG.vocab_size
    o1, o2 = apply(p, NCFG, v, a, j, contact_tokens=c), apply(p, NCFG, v2, a, j, contact_tokens=c)
    np.testing.assert_array_equal(np.asarray(o1["video_logits"][:, :t]), np.asarray(o2["video_logits"][:, :t]))
    kw = dict(num_frames=CFG.T - TH, maskgit_steps=3, temperature=1.0, return_logits=True, prompt_contact=c[:, :TH])
    args = (p, NCFG, v[:, :TH], j[:, :TH], a, jax.random.key(7))
    plain, cached = generate(*args, cached=False, **kw), generate(*args, cached=True, **kw)
    np.testing.assert_array_equal(np.asarray(cached["video_tokens"]), np.asarray(plain["video_tokens"]))
    np.testing.assert_allclose(np.asarray(cached["video_logits"]), np.asarray(plain["video_logits"]), atol=1e-4)


def test_copy_neighbours_needs_the_copy_prior_and_a_square_grid():
    with pytest.raises(ValueError, match="copy_prior"):
        WorldModelConfig.tiny(copy_neighbours=True)
    with pytest.raises(ValueError, match="square"):
        WorldModelConfig.tiny(copy_prior=True, copy_neighbours=True, S=12)
