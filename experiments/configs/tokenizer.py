"""Config dicts of ``experiments.train_tokenizer`` / ``experiments.eval_tokenizer``.

Every key can be overridden with ``--set section.key=value`` (see ``chronodreamer_jax.config``).

Sections:
  model: the ``TokenizerConfig`` fields (architecture; see ``chronodreamer_jax.tokenizer.model``).
  loss:  the ``LossConfig`` fields: ``l1``, ``l2`` weights of the pixel losses (images in [0, 1]),
         ``grad`` weight of the image-gradient L1 (sharper edges), ``fg_weight`` extra weight of
         non-black target pixels in L1/L2 (per-image weighted mean; 20 here, so the small lit
         discs of a contact splat are not traded for an all-black prediction; 0 = plain means),
         ``clip_aware`` (bool) ignores errors that the decoder's clip to [0, 1] makes exact
         (off: not a win in docs/tokenizer.md), ``entropy`` (bool) switches on
         the paper's entropy regularizer with weight ``entropy_weight``, ``alpha_sample``,
         ``alpha_batch`` and soft-assignment ``entropy_temperature``.
  optim: AdamW: peak ``lr`` reached after ``warmup_steps`` of linear warmup, then cosine decay to
         ``lr * min_lr_ratio`` at the last step; ``weight_decay``, ``b1``, ``b2``, global-norm
         gradient clipping ``grad_clip`` (0 = off).
  train: ``steps`` (total optimizer steps), ``batch_size``, ``seed`` (parameter init),
         ``log_every`` (JSONL + progress bar), ``eval_every`` (held-out PSNR, 0 = off),
         ``ckpt_every`` and ``max_to_keep`` (orbax), ``time_limit_s`` (stop, save and exit after
         this much training time; 0 = no limit), ``prefetch`` (batches a background thread
         prepares and copies to the device ahead of the step; 0 = in line; the wait per step is
         logged as ``data_wait_ms``).
  data:  ``source`` "synthetic" (``chronodreamer_jax.tokenizer.synthetic``), "npy" (``--data``) or
         "dataset" (ego RGB and contact splats of the DreamerBench archives under ``root``;
         every ``holdout_every``-th archive of a scenario is held out for evaluation),
         ``num_rgb`` / ``num_splat`` synthetic training frames (pre-rendered once), ``seed`` of
         the training frames, ``eval_seed`` and ``num_eval`` for held-out frames of each kind,
         ``splat_fraction`` of each batch drawn from splat frames (one tokenizer serves both),
         ``flip``: random horizontal flips; ``crop``: train on one random ``crop x crop`` window
         of each frame (a multiple of the spatial compression; 0 = whole frames). The tokenizer is
         fully convolutional, so it still encodes whole frames; evaluation is on whole frames.
"""

from __future__ import annotations

import copy
import dataclasses

from chronodreamer_jax.tokenizer.losses import LossConfig
from chronodreamer_jax.tokenizer.model import TokenizerConfig

# fg_weight 20 and the small config's lr 2e-3 were chosen on the demo dataset's held-out archives
# (contact-event F1 of decoded splats; docs/tokenizer.md, "Measured").
_LOSS = dataclasses.asdict(LossConfig()) | {"grad": 0.5, "fg_weight": 20.0}

SMALL = {
    "model": TokenizerConfig.small().to_dict(),
    "loss": dict(_LOSS),
    "optim": {"lr": 2e-3, "warmup_steps": 100, "min_lr_ratio": 0.05, "weight_decay": 1e-4,
              "b1": 0.9, "b2": 0.99, "grad_clip": 1.0},
    "train": {"steps": 800, "batch_size": 16, "seed": 0, "log_every": 20, "eval_every": 200,
              "ckpt_every": 200, "max_to_keep": 2, "time_limit_s": 0.0, "prefetch": 2},
    "data": {"source": "synthetic", "num_rgb": 2048, "num_splat": 2048, "seed": 0, "eval_seed": 1000,
             "num_eval": 64, "splat_fraction": 0.5, "flip": True, "crop": 0,
             "root": "data/dreamerbench", "holdout_every": 4},
}

# The paper config's settings are those of its GPU run that met the targets (docs/results.md:
# 38.15 dB held-out RGB and 41.29 dB on non-empty splats after 35,000 steps of batch 32 on
# 192-pixel crops at lr 6e-4, one H200). Its L2-weighted loss (L1 + 16 L2, no gradient term)
# trains for PSNR: the presets' L1-dominated loss reached 31.45 dB after 37,000 steps; on the
# small config the L2-weighted one gained ~2.1 dB in equal steps (docs/tokenizer.md). 10% splat
# frames are enough for the splats.
PAPER = {
    "model": TokenizerConfig.paper().to_dict(),
    "loss": dict(_LOSS) | {"l2": 16.0, "grad": 0.0},
    "optim": {"lr": 6e-4, "warmup_steps": 200, "min_lr_ratio": 0.05, "weight_decay": 1e-4,
              "b1": 0.9, "b2": 0.99, "grad_clip": 1.0},
    "train": {"steps": 35_000, "batch_size": 32, "seed": 0, "log_every": 500, "eval_every": 0,
              "ckpt_every": 4000, "max_to_keep": 3, "time_limit_s": 0.0, "prefetch": 2},
    "data": {"source": "synthetic", "num_rgb": 4096, "num_splat": 4096, "seed": 0, "eval_seed": 1000,
             "num_eval": 64, "splat_fraction": 0.1, "flip": True, "crop": 192,
             "root": "data/dreamerbench", "holdout_every": 5},
}

CONFIGS = {"small": SMALL, "paper": PAPER}


def get_config(name: str) -> dict:
    """A deep copy of the named config dict. Raises ValueError for an unknown name."""
    if name not in CONFIGS:
        raise ValueError(f"unknown tokenizer config {name!r}; known: {sorted(CONFIGS)}")
    return copy.deepcopy(CONFIGS[name])
