"""Loading a trained tokenizer from a training run directory (``experiments.train_tokenizer``).

A run directory holds ``config.json`` (the full training config; its ``model`` section is the
``TokenizerConfig``) and ``checkpoints/`` (orbax, written by ``chronodreamer_jax.train_utils``).
"""

from __future__ import annotations

import os
from typing import Optional, Tuple

import orbax.checkpoint as ocp

from chronodreamer_jax import train_utils
from chronodreamer_jax.tokenizer.model import TokenizerConfig

CHECKPOINT_DIR = "checkpoints"


def load_tokenizer(run_dir: str, step: Optional[int] = None) -> Tuple[dict, TokenizerConfig, int]:
    """``(params, cfg, step)`` of the checkpoint at ``step`` (default: the latest) of ``run_dir``.

    Raises FileNotFoundError when the run has no config or no checkpoint."""
    config = train_utils.load_config(run_dir)
    cfg = TokenizerConfig.from_dict(config["model"])
    manager = train_utils.build_checkpoint_manager(os.path.join(run_dir, CHECKPOINT_DIR), max_to_keep=None)
    step = manager.latest_step() if step is None else step
    if step is None:
        raise FileNotFoundError(f"no tokenizer checkpoint under {run_dir}")
    restored = manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore()))
    manager.close()
    return restored["state"]["params"], cfg, int(step)
