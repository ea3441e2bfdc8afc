"""Can anything predict the arm's contact events of the next frames better than their last value?

    python -m experiments.contact_predictability --data DATA_ROOT [--history 4] [--horizons 4,8,16]

Issue 6 asks the world model to beat the copy of the last prompt frame on contact-event F1. This
probe asks whether the future contact flags can be told from the past at all, from more than a
world model sees: the simulator's own state, read from the archives rather than decoded from
tokens. Per window (``history`` frames, then ``horizon`` future frames inside one episode) and
future frame ``t0 + k``, the features (:func:`contact_state_features`) are

* the contact flags of the history frames;
* the joint angles and velocities of the last history frame;
* the ego camera's position at the last history frame and its step from the frame before;
* the distance from the camera to its nearest contact point in each history frame (capped), and
  the mean contact point relative to the camera in the last one: where the objects are;
* the executed actions from ``t0`` to ``t0 + k`` summed, the action at ``t0 + k``, that sum times
  the last flag, and ``k / horizon``.

A logistic regression (``evaluation.fit_thresholded_logistic``: Newton, L2) is fitted per scenario on the
training archives (``split_archives``, as the trainers split), its threshold placed for the best F1
on the last quarter of the training episodes, and it is scored on the held-out archives against
copying the last history frame's flag. It is a probe, not a world model: where it cannot beat the
copy, the flags' changes over the horizon are not in the past and the actions (not linearly, at
this much data), and a world model that beats the token copy on contact F1 does so by noise.

``--probes logistic,mlp`` adds a nonlinear probe beside it (:func:`fit_mlp_probe`: two hidden
layers, early stopping on the same validation episodes, the threshold placed the same way).
"""

from __future__ import annotations

import argparse
import functools
import json
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from chronodreamer_jax import evaluation as ev
from chronodreamer_jax.data.windows import window_starts

FIELDS = ("collision", "q", "qdot", "action", "cam_pos", "contact_pos", "contact_valid")
# Nearest-contact distances are capped (metres) so that a frame without any contact reads as far.
DISTANCE_CAP = 1.0


def contact_state_features(flags_F, q_FJ, qdot_FJ, actions_FA, cam_pos_F3, contact_pos_FN3, contact_valid_FN,
                           segment_ids_F, *, history: int = 4, horizon: int = 4):
    """Probe inputs over every window of ``history + horizon`` frames inside one segment.

    Args:
      flags_F: ``(F,)`` arm-object contact flags (the archives' ``collision``).
      q_FJ, qdot_FJ: ``(F, J)`` joint angles and velocities; actions_FA: ``(F, A)`` executed actions.
      cam_pos_F3: ``(F, 3)`` ego camera positions; contact_pos_FN3 ``(F, N, 3)`` and contact_valid_FN
        ``(F, N)``: the simulator's contact points.
      segment_ids_F: ``(F,)`` episode id of each frame.

    Returns:
      ``(features (W*horizon, D) float64, flags (W*horizon,) bool, last_flags (W*horizon,) bool,
      window (W*horizon,) int)``: row ``w*horizon + k`` is future frame ``k`` of window ``w``
      (windows in frame order); ``last_flags`` is the copy's prediction, ``window`` the index of the
      window's first future frame ``t0`` in the arrays.
    """
    flags = np.asarray(flags_F, np.float64).ravel() > 0.5
    F = flags.size
    seg = np.asarray(segment_ids_F).ravel()
    arrays = {"q": q_FJ, "qdot": qdot_FJ, "actions": actions_FA, "cam_pos": cam_pos_F3,
              "contact_pos": contact_pos_FN3, "contact_valid": contact_valid_FN}
    arrays = {k: np.asarray(v, np.float64) for k, v in arrays.items()}
    if history < 2 or horizon < 1:
        raise ValueError(f"need history >= 2 (the camera's step) and horizon >= 1, got {history}, {horizon}")
    if seg.size != F or any(v.shape[0] != F for v in arrays.values()):
        raise ValueError(f"every field needs {F} frames (the flags'); got segment ids {seg.shape} and "
                         + ", ".join(f"{k} {v.shape}" for k, v in arrays.items()))
    if arrays["cam_pos"].shape[1:] != (3,) or arrays["contact_pos"].shape[2:] != (3,) \
            or arrays["contact_valid"].shape != arrays["contact_pos"].shape[:2]:
        raise ValueError(f"need (F, 3) camera positions, (F, N, 3) contact points and (F, N) validity, got "
                         f"{arrays['cam_pos'].shape}, {arrays['contact_pos'].shape}, {arrays['contact_valid'].shape}")
    for name, v in arrays.items():
        if not np.isfinite(v).all():
            raise ValueError(f"contact_state_features: {name} holds NaN or inf")
    cam, cp, valid = arrays["cam_pos"], arrays["contact_pos"], arrays["contact_valid"] > 0.5
    dist = np.linalg.norm(cp - cam[:, None], axis=-1)
    nearest = np.minimum(np.where(valid, dist, DISTANCE_CAP), DISTANCE_CAP).min(axis=1)  # (F,)
    mean_cp = (cp * valid[..., None]).sum(1) / np.maximum(valid.sum(1, keepdims=True), 1) - cam
    cum_actions = np.concatenate([np.zeros((1, arrays["actions"].shape[1])), np.cumsum(arrays["actions"], 0)])

    t0s = window_starts(seg, history + horizon) + history
    rows, targets, last, window = [], [], [], []
    for t0 in t0s:
        past = slice(t0 - history, t0)
        state = np.concatenate([flags[past], arrays["q"][t0 - 1], arrays["qdot"][t0 - 1], cam[t0 - 1],
                                cam[t0 - 1] - cam[t0 - 2], nearest[past], mean_cp[t0 - 1]])
        for k in range(horizon):
            pushed = cum_actions[t0 + k + 1] - cum_actions[t0]
            rows.append(np.concatenate([state, pushed, arrays["actions"][t0 + k], flags[t0 - 1] * pushed,
                                        [k / horizon]]))
            targets.append(flags[t0 + k])
            last.append(flags[t0 - 1])
            window.append(t0)
    D = history * 2 + 2 * arrays["q"].shape[1] + 9 + 3 * arrays["actions"].shape[1] + 1
    return (np.asarray(rows, np.float64).reshape(-1, D), np.asarray(targets, bool), np.asarray(last, bool),
            np.asarray(window, np.int64))


def _probe_inputs(name: str, features, flags, episodes):
    """``(N, D)`` float64 features and ``(N,)`` bool flags; raises unless there is one flag and one
    episode id per row."""
    x = np.asarray(features, np.float64)
    y = np.asarray(flags, bool).ravel()
    if x.ndim != 2 or len(x) != y.size or y.size != np.asarray(episodes).size or y.size == 0:
        raise ValueError(f"{name} wants (N, D) features with N flags and N episode ids, got {x.shape}, "
                         f"{y.shape}, {np.shape(episodes)}")
    return x, y


def fit_probe(features, flags, episodes, *, l2: float = 1.0, validation_fraction: float = 0.25) -> dict:
    """A logistic regression of ``(N, D)`` features on ``(N,)`` flags: weights on the first episodes
    (``(N,)`` ids), threshold for the best F1 on the last ``validation_fraction`` of them (on all
    rows where that part has one class only). ``{"mean", "scale", "weights", "bias", "threshold"}``."""
    x, y = _probe_inputs("fit_probe", features, flags, episodes)
    mean, scale, weights, bias, threshold, _ = ev.fit_thresholded_logistic(
        x, y, ev.validation_rows(episodes, validation_fraction), l2)
    return {"mean": mean, "scale": scale, "weights": weights, "bias": bias, "threshold": threshold}


class _ProbeMLP(nn.Module):
    """``(N, D)`` standardised features -> ``(N,)`` logits: two GELU layers of ``hidden`` units."""

    hidden: int

    @nn.compact
    def __call__(self, x):
        for _ in range(2):
            x = nn.gelu(nn.Dense(self.hidden)(x))
        return nn.Dense(1)(x)[:, 0]


@functools.lru_cache(maxsize=8)
def _mlp_train_chunk(hidden: int, steps: int, batch_size: int, lr: float, weight_decay: float):
    """``(model, optimizer, chunk, loss)``: ``chunk`` is a jitted ``(params, opt_state, key, x, y) ->
    (params, opt_state, mean loss)`` of ``steps`` AdamW steps on minibatches of ``batch_size`` rows
    drawn with replacement (one ``lax.scan``); ``loss`` the jitted ``(params, x, y)`` cross-entropy."""
    model, optimizer = _ProbeMLP(hidden), optax.adamw(lr, weight_decay=weight_decay)

    def loss(params, x, y):
        return optax.sigmoid_binary_cross_entropy(model.apply(params, x), y).mean()

    def step(carry, key):
        params, opt_state, x, y = carry
        rows = jax.random.randint(key, (batch_size,), 0, x.shape[0])
        value, grads = jax.value_and_grad(loss)(params, x[rows], y[rows])
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state, x, y), value

    @jax.jit
    def chunk(params, opt_state, key, x, y):
        (params, opt_state, _, _), losses = jax.lax.scan(step, (params, opt_state, x, y), jax.random.split(key, steps))
        return params, opt_state, losses.mean()

    return model, optimizer, chunk, jax.jit(loss)


def fit_mlp_probe(features, flags, episodes, *, hidden: int = 64, steps: int = 4000, eval_every: int = 250,
                  batch_size: int = 512, lr: float = 1e-3, weight_decay: float = 1e-4,
                  validation_fraction: float = 0.25, seed: int = 0) -> dict:
    """A two-hidden-layer MLP probe (``hidden`` GELU units each) of ``(N, D)`` features on ``(N,)``
    flags, standardised by the fitting rows. AdamW on the binary cross-entropy of minibatches of the
    first episodes' rows (``(N,)`` ids); of the parameters after every ``eval_every`` steps, the ones
    with the lowest cross-entropy on the last ``validation_fraction`` of the episodes are kept (early
    stopping), and the threshold is placed for the best F1 there. Deterministic in ``seed``.
    ``{"kind": "mlp", "mean", "scale", "params", "hidden", "threshold", "best_step"}``."""
    x, y = _probe_inputs("fit_mlp_probe", features, flags, episodes)
    if steps < eval_every or eval_every < 1:
        raise ValueError(f"fit_mlp_probe needs steps >= eval_every >= 1, got {steps} and {eval_every}")
    val = ev.validation_rows(episodes, validation_fraction)
    for name, rows in (("fitting", ~val), ("validation", val)):
        if not (y[rows].any() and not y[rows].all()):
            raise ValueError(f"fit_mlp_probe: the {name} episodes need both classes "
                             f"({int(rows.sum())} rows, {int(y[rows].sum())} positive)")
    mean, scale = x[~val].mean(0), np.maximum(x[~val].std(0), 1e-6)
    z = jnp.asarray((x - mean) / scale, jnp.float32)
    z_fit, y_fit = z[~val], jnp.asarray(y[~val], jnp.float32)
    z_val, y_val = z[val], jnp.asarray(y[val], jnp.float32)
    model, optimizer, chunk, loss_fn = _mlp_train_chunk(hidden, eval_every, batch_size, lr, weight_decay)
    key_init, key = jax.random.split(jax.random.PRNGKey(seed))
    params = model.init(key_init, z_fit[:1])
    opt_state = optimizer.init(params)
    best = (float(loss_fn(params, z_val, y_val)), 0, params)
    for done in range(eval_every, steps + 1, eval_every):
        key, sub = jax.random.split(key)
        params, opt_state, _ = chunk(params, opt_state, sub, z_fit, y_fit)
        loss = float(loss_fn(params, z_val, y_val))
        if loss < best[0]:
            best = (loss, done, params)
    params = jax.device_get(best[2])
    threshold = ev.best_threshold(np.asarray(model.apply(params, z_val)), y[val])
    return {"kind": "mlp", "mean": mean, "scale": scale, "params": params, "hidden": hidden,
            "threshold": threshold, "best_step": best[1]}


def probe_predict(probe: dict, features) -> np.ndarray:
    """``(N, D)`` features -> ``(N,)`` bool predicted flags (a :func:`fit_probe` or
    :func:`fit_mlp_probe` probe)."""
    f = np.asarray(features, np.float64)
    if probe.get("kind") == "mlp":
        z = jnp.asarray((f - probe["mean"]) / probe["scale"], jnp.float32)
        logits = np.asarray(_ProbeMLP(probe["hidden"]).apply(probe["params"], z))
    else:
        logits = ev.standardised_logits(f, probe["mean"], probe["scale"], probe["weights"], probe["bias"])
    return logits > probe["threshold"]


def _archive_features(archive, history: int, horizon: int):
    fields = {f: np.asarray(archive.frames(f)) for f in FIELDS}
    return contact_state_features(fields["collision"], fields["q"], fields["qdot"], fields["action"],
                                  fields["cam_pos"], fields["contact_pos"], fields["contact_valid"],
                                  archive.segment_ids(), history=history, horizon=horizon)


def _stack(archives, history, horizon):
    parts = []
    for i, archive in enumerate(archives):
        x, y, last, window = _archive_features(archive, history, horizon)
        # An episode id per row: the archive, then the segment of the window's first future frame.
        seg = np.asarray(archive.segment_ids())[window]
        parts.append((x, y, last, np.char.add(f"{i}:", seg.astype(str))))
    return [np.concatenate([p[j] for p in parts]) for j in range(4)]


def evaluate(train_archives: Sequence, held_archives: Sequence, *, history: int = 4,
             horizons: Sequence[int] = (4,), l2: float = 1.0, probes: Sequence[str] = ("logistic",)) -> dict:
    """Per scenario of the held-out archives and horizon: each probe's (``"probe"`` for the logistic
    one, ``"probe_mlp"`` for :func:`fit_mlp_probe`) and the copy's P/R/F1 on the held-out future
    frames, the rate of positives and of changes from the last flag."""
    unknown = set(probes) - {"logistic", "mlp"}
    if unknown or not probes:
        raise ValueError(f"probes must name 'logistic' and/or 'mlp', got {list(probes)}")
    out = {}
    for scenario in sorted({a.scenario for a in held_archives}):
        train = [a for a in train_archives if a.scenario == scenario]
        held = [a for a in held_archives if a.scenario == scenario]
        if not train:
            raise ValueError(f"scenario {scenario!r} has held-out archives but no training archive")
        for horizon in horizons:
            x_tr, y_tr, _, ep_tr = _stack(train, history, horizon)
            x_ho, y_ho, last_ho, _ = _stack(held, history, horizon)
            if y_ho.size == 0 or y_tr.size == 0:
                raise ValueError(f"{scenario}: no window of {history} + {horizon} frames inside one episode")
            row = out.setdefault(scenario, {})[str(horizon)] = {
                "frames": int(y_ho.size), "positive_rate": float(y_ho.mean()),
                "change_rate": float((y_ho != last_ho).mean()),
                "copy": ev.precision_recall_f1(last_ho, y_ho),
            }
            if "logistic" in probes:
                row["probe"] = ev.precision_recall_f1(probe_predict(fit_probe(x_tr, y_tr, ep_tr, l2=l2), x_ho), y_ho)
            if "mlp" in probes:
                mlp = fit_mlp_probe(x_tr, y_tr, ep_tr)
                row["probe_mlp"] = ev.precision_recall_f1(probe_predict(mlp, x_ho), y_ho)
                row["probe_mlp"]["best_step"] = mlp["best_step"]
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="a DreamerBench folder (token files not needed)")
    parser.add_argument("--holdout-every", type=int, default=4)
    parser.add_argument("--history", type=int, default=4)
    parser.add_argument("--horizons", default="4,8,16", help="comma list of future frames per window")
    parser.add_argument("--l2", type=float, default=1.0)
    parser.add_argument("--probes", default="logistic", help="comma list of probes: logistic, mlp")
    parser.add_argument("--out", help="write the table as JSON here")
    args = parser.parse_args(argv)
    from chronodreamer_jax.data import open_dataset
    from chronodreamer_jax.data.windows import split_archives

    train, held = split_archives(open_dataset(args.data), args.holdout_every)
    if not train or not held:
        raise SystemExit(f"need training and held-out archives; got {len(train)} and {len(held)}")
    horizons = [int(h) for h in args.horizons.split(",") if h]
    probes = [p for p in args.probes.split(",") if p]
    result = evaluate(train, held, history=args.history, horizons=horizons, l2=args.l2, probes=probes)
    columns = [c for c, p in (("probe", "logistic"), ("probe_mlp", "mlp")) if p in probes]
    print(f"{'scenario':<18} {'horizon':>7} {'frames':>7} {'pos':>6} {'change':>7} {'F1 copy':>8}"
          + "".join(f" {'F1 ' + c:>13}" for c in columns))
    for scenario, by_h in result.items():
        for h, r in by_h.items():
            print(f"{scenario:<18} {h:>7} {r['frames']:>7} {r['positive_rate']:>6.3f} {r['change_rate']:>7.3f} "
                  f"{r['copy']['f1']:>8.3f}" + "".join(f" {r[c]['f1']:>13.3f}" for c in columns))
    if args.out:
        with open(args.out, "w") as fh:
            json.dump({"history": args.history, "l2": args.l2, "probes": probes, "scenarios": result}, fh, indent=1)
    return result


if __name__ == "__main__":
    main()
