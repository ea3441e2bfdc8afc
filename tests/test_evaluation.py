"""Evaluation metrics: teacher-forced accuracy with its copy baseline, contact-event F1, AUROC."""

import jax
import numpy as np
import pytest

from chronodreamer_jax import evaluation as ev
from chronodreamer_jax import model as wm


def test_teacher_forced_metrics_counts_only_masked_positions_and_copy_baseline():
    cfg = wm.WorldModelConfig.tiny()
    params = wm.init(jax.random.PRNGKey(0), cfg)
    rng = np.random.default_rng(0)
    frame = rng.integers(0, cfg.vocab_size, (2, 1, cfg.S))
    static = np.repeat(frame, cfg.T, axis=1).astype(np.int32)  # every frame equals the last one
    batch = {"video_tokens": static, "contact_tokens": static, "actions": np.zeros((2, cfg.T, 3), np.float32),
             "joints": np.zeros((2, cfg.T, cfg.num_joints), np.float32)}
    out = jax.device_get(ev.teacher_forced_metrics(params, cfg, batch, jax.random.PRNGKey(1)))
    assert 0 < out["masked"] <= 2 * (cfg.T - 1) * cfg.S
    assert out["video_copy_correct"] == out["masked"]  # copying is perfect on a static sequence
    assert 0 <= out["video_correct"] <= out["masked"]
    assert out["video_nll"] > 0 and np.isfinite(out["contact_nll"])
    _, mask = wm.corrupt_and_mask(jax.random.PRNGKey(1), cfg, static)
    assert out["masked"] == int(np.asarray(mask).sum())


def test_precision_recall_f1_and_best_threshold():
    pred = np.array([1, 1, 0, 0, 1], bool)
    act = np.array([1, 0, 0, 1, 1], bool)
    r = ev.precision_recall_f1(pred, act)
    assert (r["tp"], r["fp"], r["fn"]) == (2, 1, 1)
    assert r["precision"] == pytest.approx(2 / 3) and r["recall"] == pytest.approx(2 / 3)
    scores = np.array([0.1, 0.2, 0.8, 0.9])
    t = ev.best_threshold(scores, [False, False, True, True])
    assert 0.2 <= t < 0.8
    assert ev.precision_recall_f1(np.zeros(3, bool), np.zeros(3, bool))["f1"] == 0.0


def test_event_thresholds_per_scenario_and_pooled():
    # Scene a's resting contacts put every frame 0.5 higher than scene b's: one pooled threshold
    # cannot separate both scenes' events, a threshold per scene does.
    rng = np.random.default_rng(0)
    flags = {"a": rng.random(200) < 0.4, "b": rng.random(200) < 0.4}
    scores = {"a": 0.5 + 0.3 * flags["a"] + 0.05 * rng.random(200), "b": 0.3 * flags["b"] + 0.05 * rng.random(200)}
    t = ev.event_thresholds(scores, flags)
    assert t["a"] == ev.best_threshold(scores["a"], flags["a"])
    assert t["pooled"] == ev.best_threshold(np.concatenate([scores["a"], scores["b"]]),
                                            np.concatenate([flags["a"], flags["b"]]))
    for g in "ab":
        assert ev.precision_recall_f1(scores[g] > t[g], flags[g])["f1"] == 1.0
    pooled_f1 = [ev.precision_recall_f1(scores[g] > t["pooled"], flags[g])["f1"] for g in "ab"]
    assert min(pooled_f1) < 0.9
    # A scene without contact in its frames cannot place a threshold: it gets the pooled one.
    t = ev.event_thresholds({**scores, "c": rng.random(50)}, {**flags, "c": np.zeros(50, bool)})
    assert t["c"] == t["pooled"]
    with pytest.raises(ValueError, match="group 'b'"):
        ev.event_thresholds(scores, {"a": flags["a"], "b": flags["b"][:10]})
    with pytest.raises(ValueError, match="same non-empty groups"):
        ev.event_thresholds(scores, {"a": flags["a"]})


def test_contact_event_scores_first_contact_split_and_auroc():
    splats = np.zeros((2, 3, 4, 4, 3), np.uint8)
    splats[0, 1, :2, :2, 0] = 255
    np.testing.assert_allclose(ev.contact_event_scores(splats), [[0, 0.25, 0], [0, 0, 0]], atol=1e-6)
    split = ev.first_contact_split([[False, True, False], [False, False, False]])
    np.testing.assert_array_equal(split, [[False, True, True], [False, False, False]])
    assert ev.auroc([0.9, 0.8, 0.1], [True, True, False]) == 1.0
    assert ev.auroc([0.5, 0.5], [True, False]) == 0.5
    assert np.isnan(ev.auroc([0.5], [True]))


def test_last_visible_tokens_matches_a_loop():
    rng = np.random.default_rng(3)
    mask_id = 99
    x = rng.integers(0, 5, (3, 6, 4)).astype(np.int32)
    x[rng.random(x.shape) < 0.5] = mask_id
    got = np.asarray(ev.last_visible_tokens(x, mask_id=mask_id))
    want = np.full(x.shape, -1, np.int32)
    for b in range(3):
        for s in range(4):
            last = -1
            for t in range(6):
                want[b, t, s] = last
                if x[b, t, s] != mask_id:
                    last = x[b, t, s]
    np.testing.assert_array_equal(got, want)


def test_next_frame_metrics_equals_one_pass_per_frame_and_copy_baseline():
    cfg = wm.WorldModelConfig.tiny()
    params = wm.init(jax.random.PRNGKey(0), cfg)
    rng = np.random.default_rng(1)
    B, T, S, t_h = 2, cfg.T, cfg.S, cfg.num_history_frames
    video = rng.integers(0, cfg.vocab_size, (B, T, S)).astype(np.int32)
    video[:, t_h] = video[:, t_h - 1]  # the first future frame repeats the last history frame
    contact = rng.integers(0, 4, (B, T, S)).astype(np.int32)  # few ids: copies often right
    batch = {"video_tokens": video, "contact_tokens": contact,
             "actions": rng.normal(size=(B, T, 3)).astype(np.float32),
             "joints": rng.normal(size=(B, T, cfg.num_joints)).astype(np.float32)}
    out = jax.device_get(ev.next_frame_metrics(params, cfg, batch))
    assert out["contact_copy_correct"] == sum(int((contact[:, t] == contact[:, t - 1]).sum()) for t in range(t_h, T))
    assert out["contact_copy_known_correct"] == sum(int((contact[:, t] == contact[:, t_h - 1]).sum())
                                                    for t in range(t_h, T))
    assert out["tokens"] == (T - t_h) * B * S
    want_ok, want_nll, want_copy = 0, 0.0, 0
    for t in range(t_h, T):
        inputs = video.copy()
        inputs[:, t:] = cfg.mask_id
        o = jax.device_get(wm.apply(params, cfg, inputs, batch["actions"], batch["joints"]))
        logits = o["video_logits"][:, t]
        factors = np.asarray(wm.factorize(video[:, t], cfg))
        want_ok += int(np.all(logits.argmax(-1) == factors, axis=-1).sum())
        logp = np.asarray(jax.nn.log_softmax(logits, axis=-1))
        want_nll += float(-np.take_along_axis(logp, factors[..., None], -1).sum())
        want_copy += int((video[:, t] == video[:, t - 1]).sum())
    assert out["video_correct"] == want_ok
    assert out["video_nll"] == pytest.approx(want_nll, rel=1e-4)
    assert out["video_copy_correct"] == want_copy >= B * S
    assert out["video_copy_correct_T"][0] == B * S


def copy_heavy_batch(cfg, seed: int, B: int = 3) -> dict:
    """Random windows whose future frames keep 60% of the last history frame's tokens."""
    rng = np.random.default_rng(seed)
    T, S, t_h = cfg.T, cfg.S, cfg.num_history_frames
    video = rng.integers(0, cfg.vocab_size, (B, T, S)).astype(np.int32)
    video[:, t_h:] = np.where(rng.random((B, T - t_h, S)) < 0.6, video[:, t_h - 1:t_h], video[:, t_h:])
    return {"video_tokens": video, "contact_tokens": video % 4,
            "actions": rng.normal(size=(B, T, 3)).astype(np.float32),
            "joints": rng.normal(size=(B, T, cfg.num_joints)).astype(np.float32)}


def margins_of_every_future_frame(params, cfg, batch):
    """``experiments.copy_margin.margin_stats`` stacked over t = T_h..T-1: three (T_f, B, S) arrays."""
    from experiments import copy_margin as cm

    parts = [jax.device_get(cm.margin_stats(params, cfg, batch, t)) for t in range(cfg.num_history_frames, cfg.T)]
    return tuple(np.stack([p[i] for p in parts]) for i in range(3))


def test_copy_margin_spans_model_argmax_to_copy_last():
    """``experiments.copy_margin``: margin 0 is the model's argmax (``next_frame_metrics``' video
    accuracy), a margin above every observed one is copy-last; margins are never negative."""
    from experiments import copy_margin as cm

    cfg = wm.WorldModelConfig.tiny()
    params = wm.init(jax.random.PRNGKey(0), cfg)
    B, T, S, t_h = 3, cfg.T, cfg.S, cfg.num_history_frames
    batch = copy_heavy_batch(cfg, 2, B)
    margin, model_ok, copy_ok = margins_of_every_future_frame(params, cfg, batch)
    assert margin.shape == (T - t_h, B, S) and np.all(margin >= -1e-5)
    ref = jax.device_get(ev.next_frame_metrics(params, cfg, batch))
    assert model_ok.sum() == ref["video_correct"] and copy_ok.sum() == ref["video_copy_correct"]
    rows = cm.accuracy_at_margins(margin, model_ok, copy_ok, [0.0, float(margin.max()) + 1.0])
    assert rows[0]["accuracy"] == pytest.approx(ref["video_correct"] / ref["tokens"])
    assert rows[1]["accuracy"] == pytest.approx(ref["video_copy_correct"] / ref["tokens"]) and rows[1]["model_used"] == 0
    assert rows[1]["model_right_where_used"] is None


def test_contact_event_thresholds_take_every_scenario_of_the_training_archives():
    """experiments.eval fits one threshold per scenario on the first archives of each scenario (the
    training list comes scenario by scenario: its first few archives would be one scene's only)."""
    from experiments.eval import contact_event_thresholds

    class FakeArchive:
        def __init__(self, scenario, level, flags):
            self.scenario, self.level, self.flags = scenario, level, np.asarray(flags, bool)
            self.read = 0

        def tokens(self, name):
            assert name == "contact_splat.bin"
            self.read += 1
            return np.full((len(self.flags), 1, 1), self.level, np.int32) + self.flags[:, None, None]

        def frames(self, name):
            assert name == "collision"
            return self.flags

    # A token's decoded splat is uniform red at (token / 10); scene b sits 0.5 above scene a.
    decode = lambda t: np.repeat(np.asarray(t, np.float32)[..., None], 3, -1) / 10.0  # noqa: E731
    flags = [0, 1, 0, 1, 1, 0]
    archives = [FakeArchive("a", 0, flags) for _ in range(6)] + [FakeArchive("b", 5, flags) for _ in range(2)]
    t = contact_event_thresholds(archives, decode, 1, 1, archives_per_scenario=4)
    assert [a.read for a in archives] == [1, 1, 1, 1, 0, 0, 1, 1]
    assert 0.0 <= t["a"] < 0.1 and 0.5 <= t["b"] < 0.6 and set(t) == {"a", "b", "pooled"}
    with pytest.raises(ValueError, match="archives_per_scenario"):
        contact_event_thresholds(archives, decode, 1, 1, archives_per_scenario=0)
    with pytest.raises(ValueError, match="no training archive"):
        contact_event_thresholds([], decode, 1, 1)
