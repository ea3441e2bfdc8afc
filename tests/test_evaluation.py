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


def _best_threshold_by_loop(scores, actual):
    """The definition: every candidate threshold scored by precision_recall_f1, the first best kept."""
    candidates = np.unique(np.concatenate([[-np.inf], scores]))
    f1s = [ev.precision_recall_f1(scores > t, actual)["f1"] for t in candidates]
    return float(candidates[int(np.argmax(f1s))])


@pytest.mark.parametrize("seed", range(6))
def test_best_threshold_equals_the_loop_over_every_candidate(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 400))
    # Rounded scores (many ties), a class balance from all-negative to all-positive, +-inf allowed.
    scores = np.round(rng.normal(size=n), int(rng.integers(0, 3)))
    scores[rng.random(n) < 0.02] = np.inf
    actual = rng.random(n) < [0.0, 0.05, 0.3, 0.5, 0.9, 1.0][seed]
    assert ev.best_threshold(scores, actual) == _best_threshold_by_loop(scores, actual)


def test_best_threshold_refuses_bad_inputs():
    with pytest.raises(ValueError, match="at least one frame"):
        ev.best_threshold([], [])
    with pytest.raises(ValueError, match="one flag per score"):
        ev.best_threshold([0.1, 0.2], [True])
    with pytest.raises(ValueError, match="NaN"):
        ev.best_threshold([0.1, np.nan], [True, False])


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


def test_contact_event_features_are_channel_means_over_grid_cells():
    rng = np.random.default_rng(0)
    splats = rng.integers(0, 256, (2, 10, 12, 3)).astype(np.uint8)
    f = ev.contact_event_features(splats, grid=4)
    assert f.shape == (2, 4 * 4 * 3)
    rows, cols = np.linspace(0, 10, 5).round().astype(int), np.linspace(0, 12, 5).round().astype(int)
    ref = np.zeros((2, 4, 4, 3))
    for b in range(2):
        for i in range(4):
            for j in range(4):
                ref[b, i, j] = splats[b, rows[i]:rows[i + 1], cols[j]:cols[j + 1]].mean((0, 1)) / 255.0
    np.testing.assert_allclose(f, ref.reshape(2, -1), atol=1e-12)
    np.testing.assert_allclose(ev.contact_event_features(splats, grid=1), splats.mean((1, 2)) / 255.0, atol=1e-12)
    assert ev.contact_event_features(splats[:, :2, :2], grid=8).shape == (2, 2 * 2 * 3)  # grid capped at H, W
    with pytest.raises(ValueError, match=r"\(\.\.\., H, W, 3\)"):
        ev.contact_event_features(splats[..., :2])
    with pytest.raises(ValueError, match="grid"):
        ev.contact_event_features(splats, grid=0)


def _resting_and_arm_splats(rng, n):
    """16 x 16 splats: a resting contact of random strength in the top-left cell in every frame and,
    in the frames with an arm contact, a weaker one in the bottom-right cell. The image's mean red
    mass mixes the two; the cells tell them apart."""
    flags = rng.random(n) < 0.4
    splats = np.zeros((n, 16, 16, 3), np.float32)
    splats[:, :4, :4, 0] = rng.uniform(0.2, 1.0, n)[:, None, None]
    splats[flags, 12:, 12:, 0] = rng.uniform(0.2, 0.4, int(flags.sum()))[:, None, None]
    return splats, flags


def test_contact_event_detector_separates_arm_contacts_that_red_mass_cannot():
    rng = np.random.default_rng(1)
    splats, flags = _resting_and_arm_splats(rng, 400)
    episodes = np.repeat(np.arange(8), 50)
    det = ev.fit_contact_event_detector(ev.contact_event_features(splats, grid=4), flags, episodes)
    assert det.grid == 4 and det.validation_f1 == 1.0
    test_splats, test_flags = _resting_and_arm_splats(rng, 400)
    assert ev.precision_recall_f1(ev.detect_contact_events(det, test_splats), test_flags)["f1"] > 0.97
    red = ev.contact_event_scores(splats)
    red_f1 = ev.precision_recall_f1(ev.contact_event_scores(test_splats) > ev.best_threshold(red, flags), test_flags)["f1"]
    assert red_f1 < 0.8
    logits = ev.contact_event_logits(det, test_splats)
    np.testing.assert_allclose(ev.contact_event_probabilities(det, test_splats), 1 / (1 + np.exp(-logits)))
    with pytest.raises(ValueError, match="48 features"):
        ev.contact_event_logits(det, test_splats[:, :2, :2])


def test_contact_event_detector_weights_are_the_penalised_logistic_optimum_of_the_first_episodes():
    rng = np.random.default_rng(2)
    f = rng.normal(size=(300, 12))
    flags = (f[:, 0] + 0.5 * rng.normal(size=300)) > 0.3
    episodes = np.repeat(np.arange(6), 50)
    det = ev.fit_contact_event_detector(f, flags, episodes, l2=3.0, validation_fraction=1 / 3)
    fit = episodes < 4  # the last third of the episodes (2 of 6) places the threshold
    np.testing.assert_allclose(det.mean, f[fit].mean(0), atol=1e-12)
    z = (f[fit] - det.mean) / det.scale
    p = 1 / (1 + np.exp(-(z @ det.weights + det.bias)))
    np.testing.assert_allclose(z.T @ (p - flags[fit]) + 3.0 * det.weights, 0, atol=1e-6)
    assert abs(np.sum(p - flags[fit])) < 1e-6  # the bias is not penalised
    logits = ((f - det.mean) / det.scale) @ det.weights + det.bias
    assert det.threshold == ev.best_threshold(logits[~fit], flags[~fit])
    assert det.validation_f1 == ev.precision_recall_f1(logits[~fit] > det.threshold, flags[~fit])["f1"]


def test_fit_event_detectors_pool_one_class_groups_and_refuse_bad_inputs():
    rng = np.random.default_rng(3)
    splats, flags = _resting_and_arm_splats(rng, 200)
    f = ev.contact_event_features(splats, grid=4)
    episodes = np.repeat(np.arange(4), 50)
    dets = ev.fit_event_detectors({"a": f, "quiet": f[:50]}, {"a": flags, "quiet": np.zeros(50, bool)},
                                  {"a": episodes, "quiet": episodes[:50]})
    assert set(dets) == {"a", "quiet", "pooled"} and dets["quiet"] is dets["pooled"]
    assert dets["a"].validation_f1 == 1.0
    always = ev.fit_contact_event_detector(f, np.ones(200, bool), episodes)
    never = ev.fit_contact_event_detector(f, np.zeros(200, bool), episodes)
    assert ev.detect_contact_events(always, splats).all() and not ev.detect_contact_events(never, splats).any()
    with pytest.raises(ValueError, match="N flags"):
        ev.fit_contact_event_detector(f, flags[:10], episodes)
    with pytest.raises(ValueError, match="g x g grid"):
        ev.fit_contact_event_detector(f[:, :5], flags, episodes)
    bad = f.copy()
    bad[3, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        ev.fit_contact_event_detector(bad, flags, episodes)
    with pytest.raises(ValueError, match="l2"):
        ev.fit_contact_event_detector(f, flags, episodes, l2=0.0)
    with pytest.raises(ValueError, match="validation_fraction"):
        ev.fit_event_detectors({"a": f}, {"a": flags}, {"a": episodes}, validation_fraction=1.0)
    with pytest.raises(ValueError, match="group 'a'"):
        ev.fit_event_detectors({"a": f}, {"a": flags[:10]}, {"a": episodes})
    with pytest.raises(ValueError, match="same non-empty groups"):
        ev.fit_event_detectors({"a": f}, {"a": flags}, {})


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


def test_contact_event_rules_take_every_scenario_of_the_training_archives():
    """experiments.eval fits one detector and one red-mass threshold per scenario on the first
    archives of each scenario (the training list comes scenario by scenario: its first few archives
    would be one scene's only)."""
    from experiments.eval import contact_event_rules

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

        def segment_ids(self):
            return np.repeat([0, 1], len(self.flags) // 2)

    # A token's decoded splat is uniform red at (token / 10); scene b sits 0.5 above scene a.
    decode = lambda t: np.repeat(np.asarray(t, np.float32)[..., None], 3, -1) / 10.0  # noqa: E731
    flags = [0, 1, 0, 1, 1, 0]
    archives = [FakeArchive("a", 0, flags) for _ in range(6)] + [FakeArchive("b", 5, flags) for _ in range(2)]
    decoded = []
    counting = lambda t: decoded.append(len(t)) or decode(t)  # noqa: E731
    detectors, t = contact_event_rules(archives, counting, 1, 1, archives_per_scenario=4)
    assert [a.read for a in archives] == [1, 1, 1, 1, 0, 0, 1, 1]
    assert decoded == [3] * 6  # every other frame of the six read archives
    assert 0.0 <= t["a"] < 0.1 and 0.5 <= t["b"] < 0.6 and set(t) == {"a", "b", "pooled"}
    assert set(detectors) == {"a", "b", "pooled"}
    for scene, level in (("a", 0), ("b", 5)):
        splats = decode(np.array([[[level]], [[level + 1]]]))
        np.testing.assert_array_equal(ev.detect_contact_events(detectors[scene], splats), [False, True])
        assert detectors[scene].validation_f1 == 1.0
    with pytest.raises(ValueError, match="archives_per_scenario"):
        contact_event_rules(archives, decode, 1, 1, archives_per_scenario=0)
    with pytest.raises(ValueError, match="frame_stride"):
        contact_event_rules(archives, decode, 1, 1, frame_stride=0)
    # Every frame (frame_stride=1) fits the same rule on this data.
    every, t_every = contact_event_rules(archives, decode, 1, 1, archives_per_scenario=4, frame_stride=1)
    for scene, level in (("a", 0), ("b", 5)):
        splats = decode(np.array([[[level]], [[level + 1]]]))
        np.testing.assert_array_equal(ev.detect_contact_events(every[scene], splats), [False, True])
    with pytest.raises(ValueError, match="no training archive"):
        contact_event_rules([], decode, 1, 1)


def test_contact_example_window_prefers_an_onset_in_the_future_frames():
    c = np.array([[0, 0, 0, 0],   # no contact
                  [1, 1, 1, 1],   # contact throughout: no onset
                  [0, 0, 0, 1],   # onset in the future
                  [0, 1, 0, 0]],  # onset in the history only
                 bool)
    assert ev.contact_example_window(c, 2) == 2
    assert ev.contact_example_window(c[:2], 2) == 1  # no onset anywhere: the first with a future contact
    assert ev.contact_example_window(c[[0, 3]], 2) is None
    # The last history frame counts as the frame before the first future frame.
    assert ev.contact_example_window(np.array([[0, 1, 1, 1], [1, 0, 1, 1]], bool), 2) == 1
    assert ev.contact_onsets(c, 2).tolist() == [False, False, True, False]
    for bad, t_h in [(c[0], 2), (c, 0), (c, 4)]:
        for fn in (ev.contact_example_window, ev.contact_onsets):
            with pytest.raises(ValueError, match="need \\(B, T\\) flags"):
                fn(bad, t_h)
