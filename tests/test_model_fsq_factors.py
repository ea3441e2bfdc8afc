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
