"""The multi-level 2-D Haar wavelet transform and its exact inverse, as pure functions.

Dimension keys: B = batch, H/W = image height/width, C = channels.

One level maps ``(B, H, W, C)`` to ``(B, H/2, W/2, 4C)``: each 2x2 pixel block ``[[a, b], [c, d]]``
becomes four sub-bands, stored band-major (output channel ``band * C + c``):

    LL = (a + b + c + d) / 4     (the block mean)
    LH = (a - b + c - d) / 4     (horizontal detail)
    HL = (a + b - c - d) / 4     (vertical detail)
    HH = (a - b - c + d) / 4     (diagonal detail)

The ``1/4`` scaling (orthonormal Haar divided by 2, as the Cosmos tokenizer's ``rescale``) keeps
the LL band in the input's value range at every level. Each further level transforms all
channels again (like the Cosmos ``Patcher``), so ``levels=2`` gives a spatial factor of 4 and
16 times the channels. The inverse is exact up to float32 rounding.
"""

from __future__ import annotations

import jax.numpy as jnp


def _check(x, levels: int, name: str) -> None:
    if x.ndim != 4:
        raise ValueError(f"{name}: expected (B, H, W, C), got shape {tuple(x.shape)}")
    if levels < 0:
        raise ValueError(f"{name}: levels must be >= 0, got {levels}")


def _dwt(x_BHWC):
    b, h, w, c = x_BHWC.shape
    if h % 2 or w % 2:
        raise ValueError(f"haar2d: height and width must be even at every level, got {h}x{w}")
    x = x_BHWC.reshape(b, h // 2, 2, w // 2, 2, c)
    a, bb = x[:, :, 0, :, 0], x[:, :, 0, :, 1]
    cc, d = x[:, :, 1, :, 0], x[:, :, 1, :, 1]
    ll = (a + bb + cc + d) * 0.25
    lh = (a - bb + cc - d) * 0.25
    hl = (a + bb - cc - d) * 0.25
    hh = (a - bb - cc + d) * 0.25
    return jnp.concatenate([ll, lh, hl, hh], axis=-1)


def _idwt(y_BHWC):
    b, h, w, c4 = y_BHWC.shape
    if c4 % 4:
        raise ValueError(f"inverse_haar2d: channels must be divisible by 4 at every level, got {c4}")
    c = c4 // 4
    ll, lh, hl, hh = (y_BHWC[..., i * c:(i + 1) * c] for i in range(4))
    a = ll + lh + hl + hh
    bb = ll - lh + hl - hh
    cc = ll + lh - hl - hh
    d = ll - lh - hl + hh
    top = jnp.stack([a, bb], axis=3)  # (B, h, w, 2, c): column offset 0, 1
    bottom = jnp.stack([cc, d], axis=3)
    x = jnp.stack([top, bottom], axis=2)  # (B, h, 2, w, 2, c)
    return x.reshape(b, h * 2, w * 2, c)


def haar2d(x, levels: int = 2):
    """``levels``-level Haar transform: ``(B, H, W, C) -> (B, H/2^l, W/2^l, C * 4^l)``.

    Raises:
      ValueError: ``x`` is not 4-D, or H or W is not divisible by ``2**levels``.
    """
    _check(x, levels, "haar2d")
    if x.shape[1] % (2 ** levels) or x.shape[2] % (2 ** levels):
        raise ValueError(f"haar2d: H and W must be divisible by {2 ** levels}, got {x.shape[1]}x{x.shape[2]}")
    for _ in range(levels):
        x = _dwt(x)
    return x


def inverse_haar2d(y, levels: int = 2):
    """Exact inverse of :func:`haar2d`: ``(B, h, w, C * 4^l) -> (B, h*2^l, w*2^l, C)``.

    Raises:
      ValueError: ``y`` is not 4-D, or its channels are not divisible by ``4**levels``.
    """
    _check(y, levels, "inverse_haar2d")
    if y.shape[-1] % (4 ** levels):
        raise ValueError(f"inverse_haar2d: channels must be divisible by {4 ** levels}, got {y.shape[-1]}")
    for _ in range(levels):
        y = _idwt(y)
    return y
