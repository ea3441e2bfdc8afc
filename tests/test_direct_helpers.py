"""More public helpers tested directly against a NumPy reference or a stated invariant: until now
each was covered only through the functions that call it (the attention variants through the
model's outputs, the scene geometry through the scenes, the detector fit through the evaluation)."""

import json
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

from chronodreamer_jax import evaluation as ev
from chronodreamer_jax import train_utils
from chronodreamer_jax.data import layout
from chronodreamer_jax.model import WorldModelConfig
from chronodreamer_jax.model import transformer as tr
from chronodreamer_jax.model.flops import attention_flops
from chronodreamer_jax.model.maskgit import check_batch
from chronodreamer_jax.sim import SimConfig, scenes
from chronodreamer_jax.sim.episode import workspace_box
from experiments.train import maybe_initialize_distributed, param_sharding_spec
from tests.test_model_core import _np_attention

CFG = WorldModelConfig.tiny()


def _np_causal_attention(q, k, v, q_time, k_time, scale):
    """(B, Q, P, H, d) x (B, K, P, H, d) -> (B, Q, P, H, d): the model tests' NumPy attention at
    each (b, p) over time, keys at times <= the query's."""
    B, Q, P_, H, d = q.shape

    def per_position(x):  # (B, T, P, H, d) -> (B * P, T, H, d)
        return np.asarray(x, np.float64).transpose(0, 2, 1, 3, 4).reshape(B * P_, x.shape[1], H, d)

    allowed = np.asarray(k_time)[None, :] <= np.asarray(q_time)[:, None]
    out = _np_attention(per_position(q), per_position(k), per_position(v), scale, allowed)
    return out.reshape(B, P_, Q, H, d).transpose(0, 2, 1, 3, 4)


def test_temporal_attention_matches_a_loop_reference_with_absolute_times():
    rng = np.random.default_rng(0)
    B, P_, H, d = 2, 3, 2, 4
    k = rng.normal(size=(B, 5, P_, H, d)).astype(np.float32)
    v = rng.normal(size=(B, 5, P_, H, d)).astype(np.float32)
    # A chunk of two queries at frames 3 and 4 against keys at frames 0..4 (as with a cache).
    q = rng.normal(size=(B, 2, P_, H, d)).astype(np.float32)
    q_time, k_time = np.array([3, 4]), np.arange(5)
    got = tr.temporal_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), jnp.asarray(q_time),
                                jnp.asarray(k_time), scale=0.5)
    np.testing.assert_allclose(np.asarray(got), _np_causal_attention(q, k, v, q_time, k_time, 0.5), atol=1e-5)
    # A query at frame 0 sees only frame 0's key: its output is that value.
    first = tr.temporal_attention(jnp.asarray(q[:, :1]), jnp.asarray(k), jnp.asarray(v), jnp.array([0]),
                                  jnp.asarray(k_time), scale=0.5)
    np.testing.assert_allclose(np.asarray(first)[:, 0], v[:, 0], atol=1e-6)


def test_temporal_attention_reduce_is_the_same_function_as_the_einsum_form():
    rng = np.random.default_rng(1)
    q, k, v = (rng.normal(size=(2, 6, 3, 2, 4)).astype(np.float32) for _ in range(3))
    t = jnp.arange(6)
    ref = tr.temporal_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), t, t, scale=0.7)
    got = tr.temporal_attention_reduce(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), scale=0.7)
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), atol=1e-5)
    np.testing.assert_allclose(np.asarray(got), _np_causal_attention(q, k, v, np.arange(6), np.arange(6), 0.7),
                               atol=1e-5)
    assert tr.temporal_attention_reduce(jnp.asarray(q, jnp.bfloat16), jnp.asarray(k, jnp.bfloat16),
                                        jnp.asarray(v, jnp.bfloat16), scale=0.7).dtype == jnp.bfloat16


def test_step_prior_log_odds_are_relative_to_staying():
    logits = np.random.default_rng(2).normal(size=(1, 2, 3, CFG.num_factored_vocabs, 3)).astype(np.float32)
    odds = np.asarray(tr.step_prior_log_odds(CFG, jnp.asarray(logits)))
    np.testing.assert_allclose(odds[..., 1], 0.0)
    np.testing.assert_allclose(odds[..., 0], logits[..., 0] - logits[..., 1], atol=1e-6)
    # Log-odds keep the softmax: exp(odds) normalised are the step probabilities.
    p = np.exp(odds) / np.exp(odds).sum(-1, keepdims=True)
    np.testing.assert_allclose(p, np.asarray(jax.nn.softmax(jnp.asarray(logits), -1)), atol=1e-6)


def _inputs(B=2, T=3):
    rng = np.random.default_rng(3)
    return (rng.integers(0, CFG.vocab_size, size=(B, T, CFG.S)).astype(np.int32),
            rng.normal(size=(B, T, CFG.action_dim)).astype(np.float32),
            rng.normal(size=(B, T, CFG.num_joints)).astype(np.float32))


def test_check_inputs_names_the_wrong_shape_and_accepts_good_inputs():
    video, actions, joints = _inputs()
    tr.check_inputs(CFG, video, actions, joints)
    with pytest.raises(ValueError, match=r"video_tokens must be \(B, T<="):
        tr.check_inputs(CFG, video[..., :-1], actions, joints)
    with pytest.raises(ValueError, match=r"video_tokens must be"):
        tr.check_inputs(CFG, np.zeros((2, CFG.T + 1, CFG.S), np.int32), np.zeros((2, CFG.T + 1, CFG.action_dim)),
                        np.zeros((2, CFG.T + 1, CFG.num_joints)))
    with pytest.raises(ValueError, match=r"actions must be \(B, T, A\)"):
        tr.check_inputs(CFG, video, actions[:, :2], joints)
    with pytest.raises(ValueError, match=r"joints must be \(B, T, N_j\)"):
        tr.check_inputs(CFG, video, actions, joints[..., :1])
    with pytest.raises(ValueError, match="integer token ids"):
        tr.check_inputs(CFG, video.astype(np.float32), actions, joints)
    # max_T widens the limit for generate's prompt + future.
    tr.check_inputs(CFG, np.zeros((1, CFG.T + 2, CFG.S), np.int32), np.zeros((1, CFG.T + 2, CFG.action_dim)),
                    np.zeros((1, CFG.T + 2, CFG.num_joints)), max_T=CFG.T + 2)


def test_check_tokens_allows_the_mask_id_only_where_asked():
    tr.check_tokens("t", np.array([0, CFG.mask_id]), CFG)
    with pytest.raises(ValueError, match=rf"\[0, {CFG.vocab_size - 1}\]"):
        tr.check_tokens("t", np.array([0, CFG.mask_id]), CFG, allow_mask=False)
    with pytest.raises(ValueError, match="min -1"):
        tr.check_tokens("t", np.array([-1, 3]), CFG)
    # Inside jit the values are unknown: only the dtype is checked, and nothing raises.
    jax.jit(lambda x: (tr.check_tokens("t", x, CFG), x)[1])(jnp.array([CFG.mask_id + 5]))


def test_check_batch_names_missing_keys_and_mismatched_contact_tokens():
    video, actions, joints = _inputs()
    batch = dict(video_tokens=video, contact_tokens=video, actions=actions, joints=joints)
    check_batch(CFG, batch)
    with pytest.raises(ValueError, match=r"batch misses \['joints'\]"):
        check_batch(CFG, {k: v for k, v in batch.items() if k != "joints"})
    with pytest.raises(ValueError, match="contact_tokens shape"):
        check_batch(CFG, {**batch, "contact_tokens": video[:, :2]})
    with pytest.raises(ValueError, match="contact_tokens ids must lie"):
        check_batch(CFG, {**batch, "contact_tokens": np.full_like(video, CFG.mask_id)})


def test_cylinder_and_bottle_vertices_have_the_stated_radii_heights_and_counts():
    cyl = scenes.cylinder_vertices(0.03, 0.05, sides=12)
    assert cyl.shape == (24, 3)
    np.testing.assert_allclose(np.hypot(cyl[:, 0], cyl[:, 1]), 0.03)
    np.testing.assert_allclose(np.sort(np.unique(cyl[:, 2])), [-0.05, 0.05])
    bottle = scenes.bottle_vertices(0.03, 0.1)
    assert bottle.shape == (64, 3)  # MJX's limit on a convex mesh's vertices
    r = np.hypot(bottle[:, 0], bottle[:, 1]).reshape(4, 16)
    z = bottle[:, 2].reshape(4, 16)
    np.testing.assert_allclose(r[:, 0], [0.03, 0.03, 0.0135, 0.0135])
    np.testing.assert_allclose(z[:, 0], [-0.1, 0.045, 0.08, 0.1])
    # The radius never grows towards the neck, so the rings' hull is the bottle's shape.
    assert np.all(np.diff(r[:, 0]) <= 0)


def test_workspace_box_scales_xy_about_the_centre_and_stays_within_reach():
    spec = types.SimpleNamespace(workspace_lo=(0.30, -0.10, 0.02), workspace_hi=(0.50, 0.10, 0.10))
    scene = types.SimpleNamespace(spec=spec)
    lo, hi = workspace_box(scene, SimConfig.demo())
    np.testing.assert_allclose(lo, spec.workspace_lo, atol=1e-7)
    np.testing.assert_allclose(hi, spec.workspace_hi, atol=1e-7)
    lo, hi = workspace_box(scene, SimConfig.demo().replace(workspace_xy_scale=0.5))
    np.testing.assert_allclose(lo, [0.35, -0.05, 0.02], atol=1e-7)
    np.testing.assert_allclose(hi, [0.45, 0.05, 0.10], atol=1e-7)
    # Enlarged past the arm's reach, the box is clipped to it (z never scales).
    lo, hi = workspace_box(scene, SimConfig.demo().replace(workspace_xy_scale=3.0))
    np.testing.assert_allclose(lo, [scenes.REACH_LO[0], -0.26, 0.02], atol=1e-7)
    np.testing.assert_allclose(hi, [scenes.REACH_HI[0], 0.26, 0.10], atol=1e-7)


def test_fit_thresholded_logistic_separates_a_linear_rule_and_falls_back_to_all_rows():
    rng = np.random.default_rng(4)
    f = rng.normal(size=(400, 3))
    flags = f[:, 0] + 0.5 * f[:, 1] > 0.2
    val = np.arange(400) % 4 == 0
    mean, scale, w, b, threshold, f1 = ev.fit_thresholded_logistic(f, flags, val, l2=0.01)
    np.testing.assert_allclose(mean, f[~val].mean(0))
    np.testing.assert_allclose(scale, f[~val].std(0))
    logits = ev.standardised_logits(f, mean, scale, w, b)
    assert f1 > 0.95 and ev.precision_recall_f1(logits > threshold, flags)["f1"] > 0.95
    assert abs(w[2]) < 0.2 * abs(w[0])  # the irrelevant feature gets little weight
    # A validation part with one class only: weights and threshold both come from every row.
    only_negative = val & ~flags
    mean2, scale2, *_ = ev.fit_thresholded_logistic(f, flags, only_negative, l2=0.01)
    np.testing.assert_allclose(mean2, f.mean(0))
    np.testing.assert_allclose(scale2, f.std(0))


def test_resolve_dims_and_coerce_field_name_the_problem():
    T, C = 3, 2
    arrays = {}
    for key, (dtype, trailing) in layout.EPISODE_SCHEMA.items():
        shape = (T,) + tuple(t if isinstance(t, int) else C for t in trailing)
        arrays[key] = np.zeros(shape, dtype)
    frames, dims = layout.resolve_dims(arrays, "ep0")
    assert frames == T and set(dims.values()) == {C}
    bad = {**arrays, "q": np.zeros((T + 1, C), np.float32)}
    with pytest.raises(ValueError, match=rf"ep0: field 'q' has {T + 1} frames, other fields {T}"):
        layout.resolve_dims(bad, "ep0")
    bad = {**arrays, "contact_force": np.zeros((T, C + 3, 3), np.float32)}
    with pytest.raises(ValueError, match=rf"ep0: field 'contact_force' has C={C + 3}, other fields C={C}"):
        layout.resolve_dims(bad, "ep0")
    bad = {**arrays, "action": np.zeros((T, 4), np.float32)}
    with pytest.raises(ValueError, match=r"ep0: field 'action' has shape \(3, 4\), expected \(T, 3\)"):
        layout.resolve_dims(bad, "ep0")
    assert layout.coerce_field("q", np.zeros((2, 2), np.float64), "x").dtype == np.float32
    # Integer fields take other integer dtypes only when no value changes, and never floats.
    assert layout.coerce_field("rgb_ego", np.array([0, 255], np.int64), "x").dtype == np.uint8
    with pytest.raises(ValueError, match="x: field 'rgb_ego' has dtype int64, expected uint8"):
        layout.coerce_field("rgb_ego", np.array([0, 256], np.int64), "x")
    with pytest.raises(ValueError, match="x: field 'rgb_ego' has dtype float64, expected uint8"):
        layout.coerce_field("rgb_ego", np.array([1.0, 2.0]), "x")
    assert layout.coerce_field("collision", np.array([0, 1], np.int8), "x").dtype == np.bool_
    assert layout.coerce_field("q", np.zeros((4, 2), np.float64)[:, ::2], "x").flags.c_contiguous


def test_attention_flops_counts_the_score_and_value_products_xla_counts():
    cfg = CFG
    B, T, P_, D = 2, cfg.T, cfg.P, cfg.d_model
    H, d = cfg.num_heads, D // cfg.num_heads
    q = jnp.zeros((B, T, P_, H, d))

    def both(q, k, v):
        s = jnp.einsum("btqhd,btkhd->bthqk", q, k)  # spatial: within a frame
        o = jnp.einsum("bthqk,btkhd->btqhd", s, v)
        t = jnp.einsum("bqphd,bkphd->bphqk", q, k)  # temporal: along time at each position
        return o, jnp.einsum("bphqk,bkphd->bqphd", t, v)

    cost = jax.jit(both).lower(q, q, q).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    assert attention_flops(cfg, B) == pytest.approx(cfg.num_layers * cost["flops"], rel=1e-6)


def test_param_sharding_spec_shards_the_largest_divisible_axis():
    assert param_sharding_spec((256, 1024), 1) == P()
    assert param_sharding_spec((), 8) == P()
    assert param_sharding_spec((256, 1024), 8) == P(None, "data")
    assert param_sharding_spec((1024, 256), 8) == P("data", None)
    assert param_sharding_spec((6, 1024), 4) == P(None, "data")
    assert param_sharding_spec((10, 12), 8) == P()  # nothing divisible: replicated
    assert param_sharding_spec((4,), 8) == P()  # smaller than the axis


def test_maybe_initialize_distributed_is_a_no_op_without_a_coordinator(monkeypatch):
    calls = []
    monkeypatch.delenv("JAX_COORDINATOR_ADDRESS", raising=False)
    monkeypatch.setattr(jax.distributed, "initialize", lambda *a, **k: calls.append(1))
    maybe_initialize_distributed()
    assert calls == []
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "localhost:1234")
    maybe_initialize_distributed()
    assert calls == [1]


def test_metrics_logger_appends_json_lines_and_converts_arrays(tmp_path):
    path = tmp_path / "sub" / "metrics.jsonl"
    with train_utils.MetricsLogger(str(path)) as log:
        rec = log.log(1, {"loss": jnp.float32(0.5), "acc": np.float64(0.25)})
    assert rec["step"] == 1 and rec["loss"] == 0.5
    with train_utils.MetricsLogger(str(path)) as log:  # a resumed run appends
        log.log(2, {"loss": 0.4})
    lines = [json.loads(x) for x in path.read_text().splitlines()]
    assert [r["step"] for r in lines] == [1, 2] and lines[0]["acc"] == 0.25
    assert train_utils.read_metrics(str(path)) == lines
