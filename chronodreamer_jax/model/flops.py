"""FLOP counts for MFU: the 6·N·tokens convention plus attention, and an exact matmul count.

tokens = B·T·S video tokens (the peer's convention); the sequence has P = S + 1 positions per frame.
Attention (per layer, forward): spatial 4·P²·D per frame (QK^T and PV), temporal 4·T²·D per
position column (the full T×T square is computed, causal or not).
"""

from __future__ import annotations

from chronodreamer_jax.model.config import WorldModelConfig


def attention_flops(cfg: WorldModelConfig, batch: int, T: int | None = None) -> float:
    """Forward attention-score and value FLOPs of all layers."""
    T = cfg.T if T is None else T
    P, D = cfg.P, cfg.d_model
    spatial = 4.0 * batch * T * P * P * D
    temporal = 4.0 * batch * P * T * T * D
    return cfg.num_layers * (spatial + temporal)


def forward_flops(cfg: WorldModelConfig, batch: int, T: int | None = None) -> float:
    """Exact forward FLOPs: every dense matmul (2·in·out per position) plus attention."""
    T = cfg.T if T is None else T
    D, F, P = cfg.d_model, cfg.d_ff, cfg.P
    positions = batch * T * P
    per_layer = 2.0 * (2 * (3 * D * D + D * D) + 2 * D * F)  # spatial+temporal qkv/out, FFN
    heads = 2.0 * batch * T * (cfg.S * D * 2 * cfg.num_factored_vocabs * cfg.factored_vocab_size
                               + D * cfg.num_joints)
    return cfg.num_layers * per_layer * positions + heads + attention_flops(cfg, batch, T)


def train_flops(cfg: WorldModelConfig, batch: int, num_params: int, T: int | None = None) -> dict:
    """FLOPs of one training step (forward + backward = 3 forwards).

    Returns {"tokens": B·T·S, "model_flops": 6·N·tokens + 3·attention (the convention the peer's MFU
    uses), "exact_flops": 3·forward_flops}.
    """
    T = cfg.T if T is None else T
    tokens = batch * T * cfg.S
    return {
        "tokens": tokens,
        "model_flops": 6.0 * num_params * tokens + 3.0 * attention_flops(cfg, batch, T),
        "exact_flops": 3.0 * forward_flops(cfg, batch, T),
    }
