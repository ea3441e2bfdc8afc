"""Pre-training the world model's ``step_prior`` on every frame triple of the training data.

The step prior (``WorldModelConfig.step_prior``; ``transformer.StepPrior``) predicts each token
factor's step (-1 / 0 / +1) from frame t-1 to t from the frames t-1 and t-2 around it and the
actions: ``experiments.step_probe`` inside the model. The probe needs about 20 passes over all
triples to beat copy-last (``docs/results.md``); the world model's training loop shows it 8
windows a step, too few in a CPU budget, so ``experiments.train`` can fit it first on every triple
(``train.step_prior_epochs``) in seconds and hand the world model a trained prior.
"""

from __future__ import annotations

import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from chronodreamer_jax.data.windows import triples_within_segments
from chronodreamer_jax.model.config import WorldModelConfig
from chronodreamer_jax.model.maskgit import step_prior_loss


def step_prior_triples(streams: Sequence) -> tuple[np.ndarray, np.ndarray]:
    """Every (t-2, t-1, t) inside one segment of every stream (``data.windows.TokenStream``):
    ``(video (N, 3, S) int32, actions (N, 3, A) float32)``."""
    videos, actions = [], []
    for stream in streams:
        seg = np.asarray(stream.segment_ids)
        t = np.arange(2, len(seg))[triples_within_segments(seg)]
        frames = t[:, None] + np.arange(-2, 1)[None]  # (N, 3)
        videos.append(np.asarray(stream.video, np.int64)[frames].astype(np.int32))
        actions.append(np.asarray(stream.actions, np.float32)[frames])
    if not videos or sum(len(v) for v in videos) == 0:
        raise ValueError("step_prior_triples: no three consecutive frames of one episode in the streams")
    return np.concatenate(videos), np.concatenate(actions)


def pretrain_step_prior(key, params, cfg: WorldModelConfig, video_N3S, actions_N3A, *, epochs: int,
                        batch: int = 32, lr: float = 1e-3):
    """Fits ``params["heads"]["video_step_prior"]`` alone on the triples with Adam (``batch`` triples
    per update, a fresh permutation per epoch); one ``lax.scan`` per epoch. Returns ``(params, losses)``
    with the mean loss of each epoch (the summed per-factor cross-entropy of ``step_prior_loss``)."""
    if not cfg.step_prior:
        raise ValueError("pretrain_step_prior: this model has no step prior (step_prior=False)")
    video_N3S, actions_N3A = jnp.asarray(video_N3S, jnp.int32), jnp.asarray(actions_N3A, jnp.float32)
    if video_N3S.ndim != 3 or video_N3S.shape[1] != 3 or actions_N3A.shape[:2] != video_N3S.shape[:2]:
        raise ValueError(f"need (N, 3, S) triples and (N, 3, A) actions, got {video_N3S.shape}, {actions_N3A.shape}")
    batch = min(batch, video_N3S.shape[0])
    steps = video_N3S.shape[0] // batch
    opt = optax.adam(lr)
    prior = params["heads"]["video_step_prior"]
    with_prior = lambda q: dict(params, heads=dict(params["heads"], video_step_prior=q))  # noqa: E731

    @functools.partial(jax.jit, donate_argnums=(0, 1))
    def epoch(prior, state, key):
        order = jax.random.permutation(key, video_N3S.shape[0])[: steps * batch].reshape(steps, batch)

        def update(carry, idx):
            prior, state = carry
            loss, grads = jax.value_and_grad(
                lambda q: step_prior_loss(with_prior(q), cfg, video_N3S[idx], actions_N3A[idx]))(prior)
            updates, state = opt.update(grads, state)
            return (optax.apply_updates(prior, updates), state), loss

        (prior, state), losses = jax.lax.scan(update, (prior, state), order)
        return prior, state, losses.mean()

    state, losses = opt.init(prior), []
    for e in range(epochs):
        prior, state, loss = epoch(prior, state, jax.random.fold_in(key, e))
        losses.append(float(loss))
    return with_prior(prior), losses
