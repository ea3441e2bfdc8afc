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


def test_contact_event_scores_first_contact_split_and_auroc():
    splats = np.zeros((2, 3, 4, 4, 3), np.uint8)
    splats[0, 1, :2, :2, 0] = 255
    np.testing.assert_allclose(ev.contact_event_scores(splats), [[0, 0.25, 0], [0, 0, 0]], atol=1e-6)
    split = ev.first_contact_split([[False, True, False], [False, False, False]])
    np.testing.assert_array_equal(split, [[False, True, True], [False, False, False]])
    assert ev.auroc([0.9, 0.8, 0.1], [True, True, False]) == 1.0
    assert ev.auroc([0.5, 0.5], [True, False]) == 0.5
    assert np.isnan(ev.auroc([0.5], [True]))
