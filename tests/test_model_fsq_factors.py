"""``factor_sizes`` (mixed-radix factors, e.g. one per FSQ channel) and ``copy_offsets`` (the copy
gate over factor values next to the copy's)."""

import json

import jax
import numpy as np
import pytest

from chronodreamer_jax.model import WorldModelConfig, apply, generate, init, loss_fn
from chronodreamer_jax.model import maskgit
from chronodreamer_jax.model import transformer as tr
from chronodreamer_jax.tokenizer import fsq
from tests.test_model_copy_prior import _inputs as copy_prior_inputs
from tests.test_model_copy_prior import assert_cached_generate_equals_uncached

SIZES = (8, 8, 4)  # 256 ids as the tiny preset, in factors of unequal size
CFG = WorldModelConfig.tiny(factor_sizes=SIZES, copy_prior=True, copy_offsets=1, copy_gate_init=1.0,
                            contact_input=True, T=6, num_history_frames=3)
TH = CFG.num_history_frames


def _inputs(B=2, seed=0, mask_rate=0.4):
    return copy_prior_inputs(B, seed, mask_rate, cfg=CFG)


def _live_gates(params, seed=1):
    h = dict(params["heads"])
    for i, name in enumerate(("video_copy_gate", "contact_copy_gate")):
        g = h[name]
        h[name] = {"kernel": jax.random.normal(jax.random.key(seed + i), g["kernel"].shape),
                   "bias": g["bias"] + jax.random.normal(jax.random.key(seed + 10 + i), g["bias"].shape)}
    return dict(params, heads=h)


def test_the_config_derives_the_vocabulary_from_the_factor_sizes():
    cfg = WorldModelConfig.paper(factor_sizes=fsq.PAPER_LEVELS)
    assert (cfg.vocab_size, cfg.num_factored_vocabs, cfg.factored_vocab_size) == (64000, 6, 8)
    assert cfg.mask_id == 64000 and cfg.radix == tuple(fsq.PAPER_LEVELS)
    assert cfg.factor_strides == (1, 8, 64, 512, 2560, 12800)
    # A JSON round trip gives a list: the config turns it back into a tuple (hashable, a jit static).
    again = WorldModelConfig.paper(factor_sizes=json.loads(json.dumps(cfg.factor_sizes)))
    assert again == cfg and hash(again) == hash(cfg)
    plain = WorldModelConfig.paper()
    assert plain.radix == (256, 256) and plain.factor_strides == (1, 256)
    assert WorldModelConfig.paper(factor_sizes=[]) == plain and hash(WorldModelConfig.paper(factor_sizes=[])) == hash(plain)


@pytest.mark.parametrize("bad, match", [
    (dict(factor_sizes=(8, 1)), "ints >= 2"), (dict(factor_sizes=(8, 2.5)), "ints >= 2"),
    (dict(factor_sizes="885"), "ints >= 2"), (dict(copy_offsets=1), "copy_offsets needs copy_prior"),
    (dict(copy_prior=True, copy_offsets=-1), "copy_offsets must be"),
    (dict(copy_context=True), "copy_context needs copy_prior"),
    (dict(copy_prior=True, copy_steps=True), "copy_steps needs copy_context"),
    (dict(next_frame_prob=1.5), "next_frame_prob must be in"),
    (dict(copy_prior=True, step_prior=True), "step_prior needs copy_prior=True and copy_offsets >= 1"),
    (dict(copy_prior=True, copy_offsets=1, step_prior=True, step_prior_hidden=0), "step_prior_hidden"),
])
def test_bad_factor_settings_raise(bad, match):
    with pytest.raises(ValueError, match=match):
        WorldModelConfig.tiny(**bad)


def test_mixed_radix_factors_are_the_fsq_digits_and_round_trip():
    cfg = WorldModelConfig.paper(factor_sizes=fsq.PAPER_LEVELS)
    ids = np.arange(cfg.vocab_size, dtype=np.int32)
    factors = np.asarray(tr.factorize(ids, cfg))
    np.testing.assert_array_equal(factors, np.asarray(fsq.indices_to_digits(ids, fsq.PAPER_LEVELS)))
    np.testing.assert_array_equal(np.asarray(tr.unfactorize(factors, cfg)), ids)
    assert np.all(factors < np.asarray(fsq.PAPER_LEVELS))
    # Equal factors keep the paper's base-V_f digits.
    plain = WorldModelConfig.paper()
    z = np.array([0, 1, 255, 256, 65535], np.int32)
    np.testing.assert_array_equal(np.asarray(tr.factorize(z, plain)), np.stack([z % 256, z // 256], -1))


def test_logits_past_a_factors_size_are_masked_and_never_sampled():
    params = _live_gates(init(jax.random.key(0), CFG))
    v, a, j, c = _inputs()
    out = apply(params, CFG, v, a, j, contact_tokens=c)
    valid = tr.factor_value_mask(CFG)
    np.testing.assert_array_equal(valid.sum(-1), SIZES)
    for key in ("video_logits", "contact_logits"):
        logits = np.asarray(out[key])
        assert np.all(logits[..., ~valid] <= -1e8) and np.all(np.abs(logits[..., valid]) < 1e4)
    batch = {"video_tokens": np.where(v == CFG.mask_id, 0, v), "contact_tokens": c, "actions": a, "joints": j}
    loss, metrics = loss_fn(params, CFG, batch, jax.random.key(1))
    assert np.isfinite(float(loss))
    got = generate(params, CFG, batch["video_tokens"][:, :TH], j[:, :TH], a, jax.random.key(2),
                   num_frames=CFG.T - TH, maskgit_steps=2, temperature=1.0, prompt_contact=c[:, :TH])
    for key in ("video_tokens", "contact_tokens"):
        ids = np.asarray(got[key])
        assert ids.min() >= 0 and ids.max() < CFG.vocab_size
        np.testing.assert_array_equal(np.asarray(tr.unfactorize(tr.factorize(ids, CFG), CFG)), ids)


def test_corruption_draws_each_factor_within_its_own_range():
    tokens = np.zeros((2, CFG.T, CFG.S), np.int32)
    out = np.asarray(maskgit.corrupt_tokens(jax.random.key(0), CFG, tokens, 1.0))
    factors = np.asarray(tr.factorize(out, CFG))
    for k, n in enumerate(SIZES):  # every value of the factor shows up, none past its size
        assert set(np.unique(factors[..., k])) == set(range(n))


def test_offset_gates_against_a_numpy_reference():
    params = _live_gates(init(jax.random.key(0), CFG))
    v, a, j, c = _inputs(B=1, seed=3)
    out = apply(params, CFG, v, a, j, contact_tokens=c)
    x = tr.trunk(params, CFG, v, a, j, contact_tokens_BTS=c)
    no_copy = tr.heads(params, CFG.replace(copy_prior=False, copy_offsets=0), x)
    hp = params["heads"]
    h = np.asarray(x, np.float64)[:, :, 1:]
    h = (h - h.mean(-1, keepdims=True)) / np.sqrt(h.var(-1, keepdims=True) + 1e-6)
    h = h * np.asarray(hp["final_norm"]["scale"]) + np.asarray(hp["final_norm"]["bias"])
    src = tr.copy_sources(CFG, v, c, history_frames=TH)
    valid = tr.factor_value_mask(CFG)
    K, R, VF = CFG.num_factored_vocabs, CFG.copy_offsets, CFG.factored_vocab_size
    for name, key, src_ids in (("video_copy_gate", "video_logits", np.asarray(src["video"])),
                               ("contact_copy_gate", "contact_logits", np.asarray(src["contact"]))):
        gate = (h @ np.asarray(hp[name]["kernel"]) + np.asarray(hp[name]["bias"])).reshape(*src_ids.shape, K, 2 * R + 1)
        want = np.zeros((*src_ids.shape, K, VF))
        for idx in np.ndindex(*src_ids.shape):
            if src_ids[idx] < 0:
                continue
            for k, (stride, size) in enumerate(zip(CFG.factor_strides, SIZES)):
                f = (src_ids[idx] // stride) % size
                for r in range(-R, R + 1):
                    if 0 <= f + r < size:
                        want[idx + (k, f + r)] = gate[idx + (k, r + R)]
        got = np.asarray(out[key]) - np.asarray(no_copy[key])
        np.testing.assert_allclose(np.where(valid, got, 0.0), want, atol=2e-4)


def test_offset_gates_start_on_the_copy_alone():
    """At init (zero kernels, bias ``copy_gate_init`` on offset 0 only) the model with offsets is the
    model with the plain copy gate."""
    p = init(jax.random.key(0), CFG)
    bias = np.asarray(p["heads"]["video_copy_gate"]["bias"]).reshape(CFG.num_factored_vocabs, 3)
    np.testing.assert_array_equal(bias, np.tile([0.0, 1.0, 0.0], (CFG.num_factored_vocabs, 1)))
    plain_cfg = CFG.replace(copy_offsets=0)
    gates = {name: init(jax.random.key(0), plain_cfg)["heads"][name] for name in ("video_copy_gate", "contact_copy_gate")}
    p_plain = dict(p, heads=dict(p["heads"], **gates))  # the same weights, the plain gates
    v, a, j, c = _inputs()
    out, ref = apply(p, CFG, v, a, j, contact_tokens=c), apply(p_plain, plain_cfg, v, a, j, contact_tokens=c)
    for key in out:
        np.testing.assert_allclose(np.asarray(out[key]), np.asarray(ref[key]), atol=1e-5)


def test_generate_cached_equals_uncached_with_offsets():
    assert_cached_generate_equals_uncached(_live_gates(init(jax.random.key(0), CFG)), CFG)


def test_the_offset_gates_are_trained():
    params = init(jax.random.key(0), CFG)
    v, a, j, c = _inputs(mask_rate=0.0)
    batch = {"video_tokens": v, "contact_tokens": c, "actions": a, "joints": j}
    grads = jax.grad(lambda p: loss_fn(p, CFG, batch, jax.random.key(3), train=False)[0])(params)
    for name in ("video_copy_gate", "contact_copy_gate"):
        g = np.asarray(grads["heads"][name]["bias"]).reshape(CFG.num_factored_vocabs, 3)
        assert np.all(np.isfinite(g)) and np.all(g != 0)


# ----------------------------------------------------------------------------- copy_context
XCFG = CFG.replace(copy_context=True)


def test_copy_context_starts_as_the_model_without_and_is_trained():
    p = init(jax.random.key(0), XCFG)
    assert not np.any(np.asarray(p["heads"]["video_copy_context_out"]["kernel"]))
    p_plain = dict(p, heads={k: w for k, w in p["heads"].items() if "copy_context" not in k})
    v, a, j, c = _inputs()
    out, ref = apply(p, XCFG, v, a, j, contact_tokens=c), apply(p_plain, CFG, v, a, j, contact_tokens=c)
    for key in out:
        np.testing.assert_array_equal(np.asarray(out[key]), np.asarray(ref[key]))
    v, a, j, c = _inputs(mask_rate=0.0)
    batch = {"video_tokens": v, "contact_tokens": c, "actions": a, "joints": j}
    grads = jax.grad(lambda q: loss_fn(q, XCFG, batch, jax.random.key(3), train=False)[0])(p)
    g = np.asarray(grads["heads"]["video_copy_context_out"]["kernel"])
    assert np.all(np.isfinite(g)) and np.any(g != 0)


def test_copy_context_sees_the_neighbours_copies():
    """With live weights, changing only a grid neighbour's token of the previous frame changes the
    copy gate's output at a cell (through the context features, with the trunk's output fixed)."""
    p = init(jax.random.key(0), XCFG)
    heads = dict(p["heads"])
    out_layer = heads["video_copy_context_out"]
    heads["video_copy_context_out"] = {"kernel": jax.random.normal(jax.random.key(5), out_layer["kernel"].shape),
                                       "bias": out_layer["bias"]}
    p = dict(p, heads=heads)
    v, a, j, c = _inputs(B=1, mask_rate=0.0)
    x = tr.trunk(p, XCFG, v, a, j, contact_tokens_BTS=c)
    src = tr.copy_sources(XCFG, v, c, history_frames=TH)
    moved = dict(src, video=np.asarray(src["video"]).copy())
    moved["video"][0, 2, 1] = (moved["video"][0, 2, 1] + 1) % XCFG.vocab_size  # cell 1 = right neighbour of cell 0
    a_out = np.asarray(tr.heads(p, XCFG, x, src)["video_logits"])
    b_out = np.asarray(tr.heads(p, XCFG, x, moved)["video_logits"])
    assert not np.allclose(a_out[0, 2, 0], b_out[0, 2, 0])  # cell 0 sees its neighbour's copy
    np.testing.assert_array_equal(a_out[0, 2, 10], b_out[0, 2, 10])  # cell 10 is not next to cell 1


def test_copy_context_works_without_offsets_too():
    cfg = XCFG.replace(copy_offsets=0)
    p = init(jax.random.key(0), cfg)
    assert p["heads"]["video_copy_context_out"]["kernel"].shape[-1] == cfg.num_factored_vocabs
    heads = dict(p["heads"])
    heads["video_copy_context_out"] = dict(heads["video_copy_context_out"], kernel=jax.random.normal(
        jax.random.key(5), heads["video_copy_context_out"]["kernel"].shape))
    v, a, j, c = _inputs()
    live = apply(dict(p, heads=heads), cfg, v, a, j, contact_tokens=c)["video_logits"]
    start = apply(p, cfg, v, a, j, contact_tokens=c)["video_logits"]
    assert not np.allclose(np.asarray(live), np.asarray(start))


# ----------------------------------------------------------------------------- copy_steps
SCFG = XCFG.replace(copy_steps=True)


def _live_context(p, seed=5):
    heads = dict(p["heads"])
    out_layer = heads["video_copy_context_out"]
    heads["video_copy_context_out"] = {"kernel": jax.random.normal(jax.random.key(seed), out_layer["kernel"].shape),
                                       "bias": out_layer["bias"]}
    return dict(p, heads=heads)


def test_copy_sources_give_the_copys_own_copy():
    """"video_prev" at (t, s) is the latest visible token before the frame "video" came from, against
    a direct loop; with a frame before frame 0 (prev_video_BS) the copy of that frame has none."""
    v, a, j, c = _inputs(B=2, seed=6, mask_rate=0.5)
    v = np.asarray(v)
    src = tr.copy_sources(SCFG, v, c, history_frames=TH)
    B, T, S = v.shape
    want_copy, want_prev = np.full((B, T, S), -1), np.full((B, T, S), -1)
    for b, t, s in np.ndindex(B, T, S):
        seen = [u for u in range(t) if v[b, u, s] != SCFG.mask_id]
        if seen:
            want_copy[b, t, s] = v[b, seen[-1], s]
            before = [u for u in range(seen[-1]) if v[b, u, s] != SCFG.mask_id]
            if before:
                want_prev[b, t, s] = v[b, before[-1], s]
    np.testing.assert_array_equal(np.asarray(src["video"]), want_copy)
    np.testing.assert_array_equal(np.asarray(src["video_prev"]), want_prev)
    assert (want_prev >= 0).any() and (want_prev < 0).any()
    prev = np.zeros((B, S), np.int32)
    with_prev = tr.copy_sources(SCFG, v, c, history_frames=TH, prev_video_BS=prev)
    from_prev = (np.asarray(with_prev["video"]) == 0) & (want_copy < 0)
    assert from_prev.any() and np.all(np.asarray(with_prev["video_prev"])[from_prev] == -1)


def test_copy_steps_start_as_the_model_without_and_see_the_steps():
    p = init(jax.random.key(0), SCFG)
    v, a, j, c = _inputs()
    p_ctx = init(jax.random.key(0), XCFG)  # the same init but for the context MLP's wider input
    p_ctx = dict(p, heads=dict(p["heads"], video_copy_context_in=p_ctx["heads"]["video_copy_context_in"]))
    out, ref = apply(p, SCFG, v, a, j, contact_tokens=c), apply(p_ctx, XCFG, v, a, j, contact_tokens=c)
    for key in out:  # the context's output layer starts at zero: its inputs do not matter yet
        np.testing.assert_array_equal(np.asarray(out[key]), np.asarray(ref[key]))
    # Live weights: changing only the copy's own copy at a cell changes the gate there and at its
    # grid neighbours (their neighbour steps), nowhere else.
    p = _live_context(p)
    v, a, j, c = _inputs(B=1, mask_rate=0.0)
    x = tr.trunk(p, SCFG, v, a, j, contact_tokens_BTS=c)
    src = tr.copy_sources(SCFG, v, c, history_frames=TH)
    moved = dict(src, video_prev=np.asarray(src["video_prev"]).copy())
    moved["video_prev"][0, 3, 0] = (moved["video_prev"][0, 3, 0] + 1) % SCFG.vocab_size
    a_out = np.asarray(tr.heads(p, SCFG, x, src)["video_logits"])
    b_out = np.asarray(tr.heads(p, SCFG, x, moved)["video_logits"])
    side = int(SCFG.S ** 0.5)
    for cell in (0, 1, side, side + 1):  # cell 0 and its neighbours
        assert not np.allclose(a_out[0, 3, cell], b_out[0, 3, cell])
    np.testing.assert_array_equal(a_out[0, 3, 2 * side + 2], b_out[0, 3, 2 * side + 2])
    np.testing.assert_array_equal(a_out[0, 2], b_out[0, 2])
    with pytest.raises(ValueError, match="video_prev"):
        tr.heads(p, SCFG, x, {k: w for k, w in src.items() if k != "video_prev"})


def test_generate_cached_equals_uncached_with_copy_steps():
    assert_cached_generate_equals_uncached(_live_context(_live_gates(init(jax.random.key(0), SCFG))), SCFG)


def test_copy_steps_are_trained():
    p = init(jax.random.key(0), SCFG)
    v, a, j, c = _inputs(mask_rate=0.0)
    batch = {"video_tokens": v, "contact_tokens": c, "actions": a, "joints": j}
    grads = jax.grad(lambda q: loss_fn(q, SCFG, batch, jax.random.key(3), train=False)[0])(p)
    g = np.asarray(grads["heads"]["video_copy_context_out"]["kernel"])
    assert np.all(np.isfinite(g)) and np.any(g != 0)


# ----------------------------------------------------------------------------- step_prior
PCFG = CFG.replace(step_prior=True, step_prior_hidden=32)


def _live_prior(p, seed=8):
    prior = dict(p["heads"]["video_step_prior"])
    prior["out"] = {"kernel": jax.random.normal(jax.random.key(seed), prior["out"]["kernel"].shape),
                    "bias": prior["out"]["bias"]}
    return dict(p, heads=dict(p["heads"], video_step_prior=prior))


def _features_reference(cfg, source, prev, actions_pair):
    """NumPy: the step prior's inputs, written out per cell."""
    sizes = np.asarray(cfg.radix, float)
    digits = lambda z: np.stack([(z // st) % n for st, n in zip(cfg.factor_strides, cfg.radix)], -1)  # noqa: E731
    B, T, S = source.shape
    side = int(S ** 0.5)
    out = []
    for b, t, s_ in np.ndindex(B, T, S):
        y, x = divmod(s_, side)
        own = digits(source[b, t, s_]).astype(float)
        step = own - digits(prev[b, t, s_]) if prev[b, t, s_] >= 0 else np.zeros(len(sizes))
        nb, nbs = [], []
        for dy, dx in tr.GRID_NEIGHBOURS:
            yy, xx = y + dy, x + dx
            inside = 0 <= yy < side and 0 <= xx < side
            n = yy * side + xx
            nb.append(digits(source[b, t, n]) - own if inside else np.zeros(len(sizes)))
            nbs.append(digits(source[b, t, n]) - digits(prev[b, t, n]) if inside and prev[b, t, n] >= 0
                       else np.zeros(len(sizes)))
        out.append(np.concatenate([own / (sizes - 1), np.concatenate(nb) / sizes.max(), step / sizes.max(),
                                   np.concatenate(nbs) / sizes.max(), actions_pair[b, t], [y / side, x / side]]))
    return np.asarray(out).reshape(B, T, S, -1)


def test_step_prior_features_against_a_numpy_reference():
    v, a, _, _ = _inputs(B=2, seed=9, mask_rate=0.0)
    v, a = np.asarray(v), np.asarray(a)
    source, prev = v[:, 1:], v[:, :-1]
    prev = prev.copy()
    prev[0, 0, :5] = -1  # no copy of the copy there: step 0
    pair = np.asarray(tr.copy_step_actions(a))[:, 1:]
    np.testing.assert_allclose(pair[:, :, :a.shape[-1]], a[:, :-1])
    np.testing.assert_allclose(pair[:, :, a.shape[-1]:], a[:, 1:])
    got = np.asarray(tr.step_prior_features(PCFG, source, prev, pair))
    np.testing.assert_allclose(got, _features_reference(PCFG, source, prev, pair), atol=1e-6)


def test_step_prior_starts_as_the_model_without_and_moves_only_the_offsets():
    p = init(jax.random.key(0), PCFG)
    assert not np.any(np.asarray(p["heads"]["video_step_prior"]["out"]["kernel"]))
    p_plain = dict(p, heads={k: w for k, w in p["heads"].items() if k != "video_step_prior"})
    v, a, j, c = _inputs()
    out, ref = apply(p, PCFG, v, a, j, contact_tokens=c), apply(p_plain, CFG, v, a, j, contact_tokens=c)
    for key in out:
        np.testing.assert_array_equal(np.asarray(out[key]), np.asarray(ref[key]))
    # Live: the video logits change by the prior's log-odds (against staying) at copy - 1 and copy + 1
    # of each factor, nowhere else; contact logits not at all.
    p = _live_prior(p)
    out = apply(p, PCFG, v, a, j, contact_tokens=c)
    np.testing.assert_array_equal(np.asarray(out["contact_logits"]), np.asarray(ref["contact_logits"]))
    src = tr.copy_sources(PCFG, v, c, history_frames=TH, actions_BTA=a)
    feats = tr.step_prior_features(PCFG, src["video"], src["video_prev"], src["step_actions"])
    logits = np.asarray(tr.StepPrior(PCFG).apply({"params": p["heads"]["video_step_prior"]}, feats))
    odds = logits - logits[..., 1:2]
    diff = np.asarray(out["video_logits"]) - np.asarray(ref["video_logits"])
    ids = np.asarray(src["video"])
    want = np.zeros_like(diff)
    for idx in np.ndindex(*ids.shape):
        if ids[idx] < 0:
            continue
        for k, (stride, size) in enumerate(zip(PCFG.factor_strides, SIZES)):
            f = (ids[idx] // stride) % size
            for r in (-1, 1):
                if 0 <= f + r < size:
                    want[idx + (k, f + r)] = odds[idx + (k, r + 1)]
    valid = tr.factor_value_mask(PCFG)
    np.testing.assert_allclose(np.where(valid, diff, 0.0), want, atol=1e-4)
    assert np.abs(want).max() > 0.1
    with pytest.raises(ValueError, match="step_actions"):
        x = tr.trunk(p, PCFG, v, a, j, contact_tokens_BTS=c)
        tr.heads(p, PCFG, x, {k: w for k, w in src.items() if k != "step_actions"})


def test_step_prior_loss_against_a_numpy_reference():
    p = _live_prior(init(jax.random.key(0), PCFG))
    v, a, _, _ = _inputs(B=2, seed=2, mask_rate=0.0)
    got = float(maskgit.step_prior_loss(p, PCFG, v, a))
    v, a = np.asarray(v), np.asarray(a)
    feats = tr.step_prior_features(PCFG, v[:, 1:-1], v[:, :-2], np.asarray(tr.copy_step_actions(a))[:, 2:])
    logits = np.asarray(tr.StepPrior(PCFG).apply({"params": p["heads"]["video_step_prior"]}, feats), np.float64)
    logp = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
    digits = lambda z: np.stack([(z // st) % n for st, n in zip(PCFG.factor_strides, PCFG.radix)], -1)  # noqa: E731
    step = np.clip(digits(v[:, 2:]) - digits(v[:, 1:-1]), -1, 1) + 1
    want = -np.take_along_axis(logp, step[..., None], -1)[..., 0].sum(-1).mean()
    np.testing.assert_allclose(got, want, rtol=1e-5)
    batch = {"video_tokens": v, "contact_tokens": np.asarray(_inputs(B=2, seed=2, mask_rate=0.0)[3]), "actions": a,
             "joints": np.asarray(_inputs(B=2, seed=2, mask_rate=0.0)[2])}
    total, metrics = loss_fn(p, PCFG, batch, jax.random.key(1), train=False)
    without, _ = loss_fn(p, PCFG.replace(step_prior_weight=0.0), batch, jax.random.key(1), train=False)
    np.testing.assert_allclose(float(metrics["loss_step_prior"]), want, rtol=1e-5)
    np.testing.assert_allclose(float(total) - float(without), want * PCFG.step_prior_weight, rtol=1e-4)


def _action_rule_sequences(cfg, rng, n):
    """Tokens whose factor 0 steps with the sign of action 0 (clipped at its range), the rest fixed."""
    a = rng.normal(size=(n, cfg.T, cfg.action_dim)).astype(np.float32)
    base = rng.integers(0, cfg.vocab_size, (n, 1, cfg.S))
    digits = np.repeat(np.stack([(base // st) % k for st, k in zip(cfg.factor_strides, cfg.radix)], -1), cfg.T, axis=1)
    digits[:, 0, :, 0] = 3
    for t in range(1, cfg.T):
        digits[:, t, :, 0] = np.clip(digits[:, t - 1, :, 0] + np.sign(a[:, t, :1]), 0, cfg.radix[0] - 1)
    return (digits * np.asarray(cfg.factor_strides)).sum(-1).astype(np.int32), a


def test_step_prior_pretraining_learns_an_action_rule():
    """pretrain_step_prior on the triples of streams whose factor 0 steps with action 0 (which
    copying the last frame cannot know): the loss falls and held-out steps are predicted; only the
    prior's parameters change; the triples never cross an episode."""
    from chronodreamer_jax.data.windows import TokenStream
    from chronodreamer_jax.model.step_prior import pretrain_step_prior, step_prior_triples

    cfg, rng = PCFG, np.random.default_rng(0)
    v, a = _action_rule_sequences(cfg, rng, 48)
    streams = []
    for i in range(0, 48, 8):  # 8 episodes of T frames per stream
        f = v[i:i + 8].reshape(-1, cfg.S)
        streams.append(TokenStream(f"s{i}", f, f, a[i:i + 8].reshape(-1, cfg.action_dim),
                                   np.zeros((len(f), cfg.num_joints), np.float32), np.repeat(np.arange(8), cfg.T),
                                   np.zeros(len(f), bool)))
    video, actions = step_prior_triples(streams)
    assert video.shape == (48 * (cfg.T - 2), 3, cfg.S) and actions.shape == (48 * (cfg.T - 2), 3, cfg.action_dim)
    np.testing.assert_array_equal(video[: cfg.T - 2, 0], v[0, : cfg.T - 2])  # episode 0, then episode 1
    np.testing.assert_array_equal(video[cfg.T - 2, 0], v[1, 0])
    p0 = init(jax.random.key(0), cfg)
    p, losses = pretrain_step_prior(jax.random.key(1), p0, cfg, video, actions, epochs=30, lr=3e-3)
    assert losses[-1] < 0.5 * losses[0]
    for name in p["heads"]:
        if name != "video_step_prior":
            jax.tree_util.tree_map(np.testing.assert_array_equal, p["heads"][name], p0["heads"][name])
    jax.tree_util.tree_map(np.testing.assert_array_equal, p["blocks"], p0["blocks"])
    v, a = _action_rule_sequences(cfg, rng, 16)
    feats = tr.step_prior_features(cfg, v[:, 1:-1], v[:, :-2], np.asarray(tr.copy_step_actions(a))[:, 2:])
    logits = np.asarray(tr.StepPrior(cfg).apply({"params": p["heads"]["video_step_prior"]}, feats))
    digits0 = v // cfg.factor_strides[0] % cfg.radix[0]
    true_step = np.clip(digits0[:, 2:] - digits0[:, 1:-1], -1, 1) + 1
    assert (logits[..., 0, :].argmax(-1) == true_step).mean() > 0.9
    with pytest.raises(ValueError, match="no step prior"):
        pretrain_step_prior(jax.random.key(1), init(jax.random.key(0), CFG), CFG, video, actions, epochs=1)
    with pytest.raises(ValueError, match="no three consecutive frames"):
        step_prior_triples([TokenStream("x", v[0, :2], v[0, :2], a[0, :2], np.zeros((2, 4)), np.arange(2),
                                        np.zeros(2, bool))])


def test_generate_cached_equals_uncached_with_the_step_prior():
    assert_cached_generate_equals_uncached(_live_prior(_live_gates(init(jax.random.key(0), PCFG))), PCFG)
