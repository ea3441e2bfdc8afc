"""experiments.contact_predictability: features against a direct computation, windows inside one
episode, a probe that finds a rule the copy misses, and bad inputs."""
import numpy as np
import pytest

from chronodreamer_jax import evaluation as ev
from experiments.contact_predictability import (DISTANCE_CAP, contact_state_features, evaluate, fit_mlp_probe,
                                                fit_probe, probe_predict)


def _stream(rng, F, J=4, A=3, N=5):
    return dict(flags_F=rng.random(F) < 0.4, q_FJ=rng.normal(size=(F, J)), qdot_FJ=rng.normal(size=(F, J)),
                actions_FA=rng.normal(size=(F, A)), cam_pos_F3=rng.normal(size=(F, 3)) * 0.1,
                contact_pos_FN3=rng.normal(size=(F, N, 3)) * 0.3, contact_valid_FN=rng.random((F, N)) < 0.5)


def test_features_match_a_direct_computation_and_windows_stay_in_one_episode():
    rng = np.random.default_rng(0)
    F, Th, Tf = 20, 3, 2
    s = _stream(rng, F)
    s["contact_valid_FN"][7] = False  # a frame without contacts: its nearest distance is the cap
    seg = np.array([0] * 12 + [1] * 8)
    x, y, last, window = contact_state_features(**s, segment_ids_F=seg, history=Th, horizon=Tf)
    # Windows of 5 frames: starts 0..7 in episode 0, 12..15 in episode 1; none across frame 12.
    np.testing.assert_array_equal(np.unique(window), np.r_[np.arange(3, 11), np.arange(15, 19)])
    assert x.shape == (12 * Tf, 2 * Th + 8 + 9 + 9 + 1) and y.shape == last.shape == (12 * Tf,)
    for row, (t0, k) in enumerate([(t0, k) for t0 in np.unique(window) for k in range(Tf)]):
        flags = s["flags_F"].astype(float)
        cam = s["cam_pos_F3"]
        near = []
        for t in range(t0 - Th, t0):
            d = [np.linalg.norm(p - cam[t]) for p, v in zip(s["contact_pos_FN3"][t], s["contact_valid_FN"][t]) if v]
            near.append(min(d + [DISTANCE_CAP]))
        valid = s["contact_valid_FN"][t0 - 1]
        mean_cp = (s["contact_pos_FN3"][t0 - 1][valid].mean(0) if valid.any() else np.zeros(3)) - cam[t0 - 1]
        pushed = s["actions_FA"][t0:t0 + k + 1].sum(0)
        expected = np.concatenate([flags[t0 - Th:t0], s["q_FJ"][t0 - 1], s["qdot_FJ"][t0 - 1], cam[t0 - 1],
                                   cam[t0 - 1] - cam[t0 - 2], near, mean_cp, pushed, s["actions_FA"][t0 + k],
                                   flags[t0 - 1] * pushed, [k / Tf]])
        np.testing.assert_allclose(x[row], expected, rtol=1e-9, atol=1e-12)
        assert y[row] == s["flags_F"][t0 + k] and last[row] == s["flags_F"][t0 - 1]


def _rule_stream(rng, F):
    """Contact while the frame's vertical action is below -0.3 (pressing down): it changes often, so
    copying the last flag is wrong on many future frames."""
    s = _stream(rng, F)
    s["flags_F"] = s["actions_FA"][:, 2] < -0.3
    return s


def test_the_probe_learns_a_rule_the_copy_misses():
    rng = np.random.default_rng(1)
    tr = _rule_stream(rng, 1200)
    ho = _rule_stream(rng, 400)
    seg_tr = np.repeat(np.arange(8), 150)
    x_tr, y_tr, _, w_tr = contact_state_features(**tr, segment_ids_F=seg_tr, history=4, horizon=1)
    x_ho, y_ho, last_ho, _ = contact_state_features(**ho, segment_ids_F=np.zeros(400), history=4, horizon=1)
    probe = fit_probe(x_tr, y_tr, seg_tr[w_tr])
    copy_f1 = ev.precision_recall_f1(last_ho, y_ho)["f1"]
    probe_f1 = ev.precision_recall_f1(probe_predict(probe, x_ho), y_ho)["f1"]
    assert copy_f1 < 0.7 and probe_f1 > 0.9


def _xor_rows(rng, n, d=6):
    """Flags that are the sign of x0 * x1: no linear rule separates them, a small MLP does."""
    x = rng.normal(size=(n, d))
    return x, x[:, 0] * x[:, 1] > 0


def test_the_mlp_probe_learns_a_nonlinear_rule_that_the_logistic_one_cannot():
    rng = np.random.default_rng(3)
    x_tr, y_tr = _xor_rows(rng, 2000)
    x_ho, y_ho = _xor_rows(rng, 1000)
    episodes = np.repeat(np.arange(8), 250)
    mlp = fit_mlp_probe(x_tr, y_tr, episodes, steps=1500, eval_every=250)
    logistic = fit_probe(x_tr, y_tr, episodes)
    acc = lambda probe: float((probe_predict(probe, x_ho) == y_ho).mean())  # noqa: E731
    assert acc(mlp) > 0.9 and acc(logistic) < 0.65
    assert 0 < mlp["best_step"] <= 1500
    again = fit_mlp_probe(x_tr, y_tr, episodes, steps=1500, eval_every=250)  # deterministic in the seed
    assert again["threshold"] == mlp["threshold"] and again["best_step"] == mlp["best_step"]
    np.testing.assert_array_equal(probe_predict(again, x_ho), probe_predict(mlp, x_ho))
    with pytest.raises(ValueError, match="both classes"):
        fit_mlp_probe(x_tr, np.zeros(2000, bool), episodes)
    with pytest.raises(ValueError, match="steps >= eval_every"):
        fit_mlp_probe(x_tr, y_tr, episodes, steps=100, eval_every=250)
    with pytest.raises(ValueError, match="fit_mlp_probe wants"):
        fit_mlp_probe(x_tr[:5], y_tr, episodes)
    with pytest.raises(ValueError, match="probes must name"):
        evaluate([], [], probes=("forest",))


def test_bad_inputs_raise():
    rng = np.random.default_rng(2)
    s = _stream(rng, 10)
    with pytest.raises(ValueError, match="history >= 2"):
        contact_state_features(**s, segment_ids_F=np.zeros(10), history=1)
    with pytest.raises(ValueError, match="every field needs 10 frames"):
        contact_state_features(**s, segment_ids_F=np.zeros(9))
    s["cam_pos_F3"][3, 1] = np.nan
    with pytest.raises(ValueError, match="cam_pos holds NaN"):
        contact_state_features(**s, segment_ids_F=np.zeros(10))
    with pytest.raises(ValueError, match="fit_probe wants"):
        fit_probe(np.zeros((4, 3)), np.zeros(3, bool), np.zeros(4))
