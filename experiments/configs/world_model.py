"""Config dicts of ``experiments.train`` (the world model) and ``experiments.eval``.

Every key can be overridden with ``--set section.key=value`` (``chronodreamer_jax.config``);
an unknown key is an error.

Sections:
  model: ``preset`` "tiny" | "paper" (``WorldModelConfig.tiny()`` / ``.paper()``) and any
         ``WorldModelConfig`` field to override (None = keep the preset's value).
  optim: AdamW with peak ``lr`` after ``warmup_steps`` of linear warmup, cosine decay to
         ``lr * min_lr_ratio`` at the last step; ``weight_decay``, ``b1``, ``b2``; global-norm
         clipping ``grad_clip`` (0 = off).
  train: ``steps``, ``batch_size`` (global, over all devices and hosts), ``seed`` (init and
         masking keys), ``log_every`` (JSONL, progress bar), ``ckpt_every`` (orbax; also on
         SIGTERM/SIGINT and at the end), ``max_to_keep``, ``time_limit_s`` (stop, save, exit; 0 = none),
         ``step_prior_epochs`` (a ``model.step_prior`` model: passes over every frame triple of the
         training archives that fit the prior alone before the first step, 0 = none).
  data:  ``source`` "dataset" (token files of ``root``, see ``make tokens``) or "synthetic"
         (``synthetic_streams``: learnable random tokens, for tests and smoke runs);
         ``scenarios`` (comma list, "" = all), ``holdout_every`` (every n-th archive of a scenario
         is held out for evaluation; 0 = none), ``contact_oversample`` (>1 oversamples windows
         with future contact), ``prefetch`` batches, ``shuffle_seed``.
  mesh:  ``data`` devices on the data-parallel axis (-1 = all), ``param_sharding`` (shard
         parameters and optimizer state over the data axis too, FSDP-style).
"""

from __future__ import annotations

import copy

_MODEL_FIELDS_NONE = {
    "num_layers": None, "d_model": None, "num_heads": None, "d_ff": None, "T": None, "S": None,
    "vocab_size": None, "num_factored_vocabs": None, "factored_vocab_size": None, "num_joints": None,
    "num_history_frames": None, "dtype": None, "remat": None, "remat_policy": None, "dropout": None,
    "spatial_attn_impl": None, "attn_pad_multiple": None, "temporal_attn_impl": None,
    "temporal_prenorm": None, "init_std": None, "lean_activations": None,
    "tie_video_head": None, "temporal_identity_init": None, "zero_init_residual": None,
    "non_mlm_prob": None, "max_corruption_rate": None, "scan_layers": None, "scan_unroll": None,
    "contact_input": None, "copy_prior": None, "copy_gate_init": None, "copy_neighbours": None,
    "factor_sizes": None, "copy_offsets": None, "copy_context": None,
    "copy_steps": None, "next_frame_prob": None, "step_prior": None, "step_prior_hidden": None,
    "step_prior_weight": None, "copy_margin": None, "contact_copy_margin": None, "gelu": None,
}

PAPER = {
    # Blocks rematerialised in the backward pass: without it the paper config needs 52 GiB of
    # activations at batch 4 and 104 GiB at batch 8; with it, 9.4 GiB at batch 16, and the step is
    # faster per token (an H100: 303k tokens/s at batch 4 without, 421k at batch 16 with;
    # docs/benchmarks.md, sixth session).
    # The LayerNorms and GELU through custom VJPs that keep only their inputs (the same functions
    # and gradients): an H100, batch 16 with remat, 421k -> 459k tokens/s and 9.4 -> 8.3 GiB
    # (docs/benchmarks.md, eleventh session). The rematerialised blocks keep cuDNN's flash-forward
    # outputs (remat_policy "attention"), so the backward pass does not run that forward again: an
    # H200, lean, batch 16: 502.9 -> 464.5 ms per step, 8.8 -> 12.7 GiB (thirty-third session).
    "model": {"preset": "paper", **_MODEL_FIELDS_NONE, "remat": True, "lean_activations": True,
              "remat_policy": "attention"},
    "optim": {"lr": 3e-4, "warmup_steps": 500, "min_lr_ratio": 0.1, "weight_decay": 0.05, "b1": 0.9,
              "b2": 0.95, "grad_clip": 1.0},
    "train": {"steps": 20000, "batch_size": 16, "seed": 0, "log_every": 50, "ckpt_every": 1000,
              "max_to_keep": 3, "time_limit_s": 0.0, "step_prior_epochs": 0},
    "data": {"source": "dataset", "root": "data/dreamerbench", "scenarios": "", "holdout_every": 5,
             "contact_oversample": 1.0, "prefetch": 4, "shuffle_seed": 0, "synthetic_vocab": 0},
    "mesh": {"data": -1, "param_sharding": False},
}

# The demo: a small model on the demo dataset (64x64 frames -> 8x8 tokens), minutes on a CPU.
DEMO = copy.deepcopy(PAPER)
DEMO["model"].update(preset="paper", remat=None, lean_activations=None,  # (10% slower on the 2-core CPU)
                     num_layers=4, d_model=128, num_heads=4, d_ff=512, T=8, S=64,
                     num_history_frames=4, dtype="float32",
                     # Copy-friendly initialisation for a 600-step CPU budget (docs/results.md, third
                     # session): a tied video head, identity temporal value/output projections,
                     # zero-initialised spatial/FFN outputs; the equations are the paper's.
                     tie_video_head=True, temporal_identity_init=True, zero_init_residual=True,
                     # 4 layers unrolled: ~10% faster CPU steps than lax.scan (no stacked residuals).
                     scan_layers=False,
                     # History contact tokens as an input, as the paper's text has it (docs/results.md,
                     # fourth session: contact F1 0.13/0.35 -> 0.51/0.78, gate 50% -> 65% fewer collisions).
                     contact_input=True,
                     # A learned copy gate on the logits, starting at 5 (docs/results.md, fifth session):
                     # next-frame video accuracy 0.06 below copy-last -> equal to it. With the copy in
                     # the gate, small embeddings (init_std 0.02) start the model as copy-last, and the
                     # paper's random token corruption is off (+0.002-0.007 accuracy without it).
                     copy_prior=True, copy_gate_init=5.0, max_corruption_rate=0.0,
                     # The first model above copy-last on video tokens (docs/results.md, eleventh and
                     # twelfth sessions; needs make data's 32 episodes per scenario, it overfits 8):
                     # the copy gate per FSQ channel of the demo tokenizer (levels 8,8,8,5,5,5) with
                     # steps of one level, a step prior of the copy's neighbourhood, history and
                     # actions (pre-trained below), half the samples masked as whole next frames ...
                     factor_sizes=(8, 8, 8, 5, 5, 5), copy_offsets=1, step_prior=True, next_frame_prob=0.5,
                     # ... and the decision margins that are best on the training archives (0.5 of
                     # 0 / 0.5 / 1, video and contact): held out, every scenario's video accuracy
                     # beats copy-last; contact only reaches the copy of the last known contact.
                     copy_margin=0.5, contact_copy_margin=0.5)
DEMO["optim"].update(lr=3e-3, warmup_steps=50, weight_decay=0.01)
# The step prior: 4 passes over make data's frame triples (38,400 frames in 300-frame episodes);
# 20 passes over the former 64-frame data (8,192 frames) were about as many updates.
# 400 steps (was 600): make train took 9-12 minutes with 600 on the 2-core CPU, and the 600-step
# run's checkpoint at step 400 already beat copy-last on teacher-forced video accuracy in every
# scenario by as much as its last one (docs/results.md, eighteenth session).
DEMO["train"].update(steps=400, batch_size=8, log_every=20, ckpt_every=200, step_prior_epochs=4)
# No contact oversampling with the copy prior (docs/results.md, fifth session: contact F1 up in all
# three scenarios with contact, the gate 58% -> 85% fewer collisions); it helped without the prior.
DEMO["data"].update(prefetch=2, holdout_every=4, contact_oversample=1.0)

# Synthetic tokens with the tiny model: seconds on a CPU (tests, smoke runs).
TINY = copy.deepcopy(PAPER)
TINY["model"].update(preset="tiny", remat=None, lean_activations=None)
TINY["optim"].update(lr=3e-3, warmup_steps=5, weight_decay=0.0)
TINY["train"].update(steps=30, batch_size=8, log_every=5, ckpt_every=10)
TINY["data"].update(source="synthetic", prefetch=2, holdout_every=0, synthetic_vocab=256)

CONFIGS = {"paper": PAPER, "demo": DEMO, "tiny": TINY}


def get_config(name: str) -> dict:
    if name not in CONFIGS:
        raise ValueError(f"unknown config {name!r}; known: {sorted(CONFIGS)}")
    return copy.deepcopy(CONFIGS[name])
