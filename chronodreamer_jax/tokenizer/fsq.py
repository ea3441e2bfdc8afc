"""Finite-scalar quantization (FSQ, Mentzer et al. 2023), as in the Cosmos DI8x8 tokenizer.

Dimension keys: ... = any leading dims (batch, height, width), C = latent channels (one per level),
L = levels of one channel.

Each of the ``C = len(levels)`` latent channels is bounded, rounded to ``levels[i]`` integer
values, and rescaled to the ``[-1, 1]`` grid: ``levels=(8, 8, 8, 5, 5, 5)`` gives 64,000 codes.

- Bounding (``bound``): ``tanh(z + shift) * half_l - offset`` with ``half_l = (L - 1)(1 - eps)/2``,
  ``offset = 0.5`` for even L (so the rounded values are ``-L/2 .. L/2 - 1``) and 0 for odd L
  (``-(L-1)/2 .. (L-1)/2``); ``shift = atanh(offset / half_l)`` makes ``z = 0`` map to 0.
- Rounding uses a straight-through gradient (``round_ste``): the forward pass rounds, the backward
  pass is the identity.
- Codes (``quantize`` output) are the rounded values divided by ``L // 2``; for L = 8 that is
  ``{-1, -0.75, ..., 0.75}``, for L = 5 ``{-1, -0.5, 0, 0.5, 1}``.
- A code's index is the mixed-radix number of its level digits ``d_i = code_i * (L_i // 2) +
  L_i // 2 in [0, L_i)``, channel 0 the least significant digit.

The world model predicts each index as two factors of 256: ``index = z1 * 256 + z0`` with
``z0, z1 in [0, 256)`` (``split_index`` / ``merge_index``); 64,000 codes use ``z1 < 250``.
"""

from __future__ import annotations

from typing import Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

PAPER_LEVELS: Tuple[int, ...] = (8, 8, 8, 5, 5, 5)
FACTOR_VOCAB = 256  # V_f: the vocabulary of each of the K = 2 index factors.


def codebook_size(levels: Sequence[int]) -> int:
    """The number of codes, ``prod(levels)`` (64,000 for the paper's levels)."""
    return int(np.prod(levels))


def _consts(levels: Sequence[int]):
    levels_C = np.asarray(levels, dtype=np.int64)
    if levels_C.ndim != 1 or levels_C.size == 0 or np.any(levels_C < 2):
        raise ValueError(f"FSQ levels must be a non-empty sequence of ints >= 2, got {levels}")
    half_width_C = (levels_C // 2).astype(np.float32)
    basis_C = np.concatenate([[1], np.cumprod(levels_C[:-1])]).astype(np.int64)
    return levels_C, half_width_C, basis_C


def round_ste(x):
    """Rounds in the forward pass; identity gradient in the backward pass (straight-through)."""
    return x + jax.lax.stop_gradient(jnp.round(x) - x)


def bound(z, levels: Sequence[int], eps: float = 1e-3):
    """Squashes ``z (..., C)`` into each channel's range in level units (before rounding)."""
    levels_C, _, _ = _consts(levels)
    if z.shape[-1] != levels_C.size:
        raise ValueError(f"FSQ: last dim {z.shape[-1]} != number of levels {levels_C.size}")
    half_l = (levels_C - 1) * (1.0 - eps) / 2.0
    offset = np.where(levels_C % 2 == 0, 0.5, 0.0)
    shift = np.arctanh(offset / half_l)
    return (jnp.tanh(z + shift.astype(np.float32)) * half_l.astype(np.float32)
            - offset.astype(np.float32))


def quantize(z, levels: Sequence[int] = PAPER_LEVELS):
    """Quantizes ``z (..., C)`` to codes on the ``[-1, 1]`` grid, straight-through gradient."""
    _, half_width_C, _ = _consts(levels)
    return round_ste(bound(z, levels)) / half_width_C


def codes_to_indices(codes, levels: Sequence[int] = PAPER_LEVELS):
    """Codes ``(..., C)`` on the quantized grid -> int32 indices ``(...)`` in ``[0, prod(levels))``."""
    _, half_width_C, basis_C = _consts(levels)
    digits = jnp.round(codes * half_width_C + half_width_C).astype(jnp.int32)
    return jnp.sum(digits * basis_C.astype(np.int32), axis=-1).astype(jnp.int32)


def indices_to_digits(indices, levels: Sequence[int] = PAPER_LEVELS):
    """Int indices ``(...)`` -> int32 level digits ``(..., C)``, ``d_c in [0, L_c)``, the mixed
    radix of the index: ``index = sum_c d_c * prod(levels[:c])``."""
    levels_C, _, basis_C = _consts(levels)
    indices = jnp.asarray(indices).astype(jnp.int32)[..., None]
    return (indices // basis_C.astype(np.int32)) % levels_C.astype(np.int32)


def indices_to_codes(indices, levels: Sequence[int] = PAPER_LEVELS):
    """Int indices ``(...)`` -> float32 codes ``(..., C)``; the exact inverse of ``codes_to_indices``."""
    _, half_width_C, _ = _consts(levels)
    digits = indices_to_digits(indices, levels)
    return (digits.astype(jnp.float32) - half_width_C) / half_width_C


def split_index(indices):
    """``index -> (z0, z1)`` with ``index = z1 * 256 + z0``; both int32 in ``[0, 256)``."""
    indices = jnp.asarray(indices).astype(jnp.int32)
    return indices % FACTOR_VOCAB, indices // FACTOR_VOCAB


def merge_index(z0, z1):
    """``(z0, z1) -> z1 * 256 + z0`` (int32), the inverse of :func:`split_index`."""
    return (jnp.asarray(z1).astype(jnp.int32) * FACTOR_VOCAB + jnp.asarray(z0).astype(jnp.int32))


def entropy_terms(z, levels: Sequence[int] = PAPER_LEVELS, temperature: float = 0.1):
    """Per-sample and batch entropies of soft code assignments, factorized per channel.

    The paper's regularizer is ``alpha_sample * H_sample - alpha_batch * H_batch`` over soft
    assignments of each token to the codes. A softmax over all 64,000 codes per token would cost
    64,000 floats per token, so the assignment is the product of per-channel softmaxes over each
    channel's levels, ``p_i(l) ~ exp(-(bound(z)_i - l)^2 / temperature)``. For such a product
    distribution the per-token entropy is exactly the sum of the channel entropies; the batch
    entropy uses the per-channel marginals of the batch mean (an upper bound of the joint
    entropy, maximal exactly when every channel's levels are used uniformly).

    Args:
      z: pre-quantization latents ``(..., C)``; every leading position is one token.
    Returns:
      ``(h_sample, h_batch)``, scalars in nats.
    """
    levels_C, _, _ = _consts(levels)
    bounded = bound(z, levels).reshape(-1, levels_C.size)  # (N, C)
    h_sample = 0.0
    h_batch = 0.0
    for i, n_levels in enumerate(levels_C):
        grid_L = jnp.arange(n_levels, dtype=jnp.float32) - float(n_levels // 2)  # rounded values
        logits_NL = -jnp.square(bounded[:, i:i + 1] - grid_L) / temperature
        logp_NL = jax.nn.log_softmax(logits_NL, axis=-1)
        p_NL = jnp.exp(logp_NL)
        h_sample = h_sample + jnp.mean(-jnp.sum(p_NL * logp_NL, axis=-1))
        mean_L = jnp.mean(p_NL, axis=0)
        h_batch = h_batch - jnp.sum(mean_L * jnp.log(mean_L + 1e-10))
    return h_sample, h_batch


def entropy_loss(z, levels: Sequence[int] = PAPER_LEVELS, alpha_sample: float = 1.0,
                 alpha_batch: float = 1.0, temperature: float = 0.1):
    """The paper's entropy regularizer ``alpha_sample * H_sample - alpha_batch * H_batch``."""
    h_sample, h_batch = entropy_terms(z, levels, temperature)
    return alpha_sample * h_sample - alpha_batch * h_batch
