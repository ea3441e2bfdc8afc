"""Image-quality and codebook metrics: PSNR, SSIM (Gaussian window), codebook usage.

Dimension keys: B = batch, H/W = image height/width, C = channels.

SSIM is the standard one of Wang et al. (2004): an 11x11 Gaussian window with sigma 1.5,
``K1 = 0.01``, ``K2 = 0.03``, valid filtering (no padding), computed per channel and averaged
over channels and pixels; images are floats with ``data_range`` (1.0 for [0, 1]).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def psnr(x_BHWC, y_BHWC, data_range: float = 1.0):
    """Per-image PSNR in dB ``(B,)``; identical images give ``inf``."""
    x = jnp.asarray(x_BHWC, jnp.float32)
    y = jnp.asarray(y_BHWC, jnp.float32)
    mse = jnp.mean(jnp.square(x - y), axis=(1, 2, 3))
    return 10.0 * jnp.log10(data_range ** 2 / mse)


def gaussian_window(size: int = 11, sigma: float = 1.5) -> np.ndarray:
    """The normalized 1-D Gaussian window ``(size,)``."""
    coords = np.arange(size, dtype=np.float64) - (size - 1) / 2.0
    g = np.exp(-(coords ** 2) / (2.0 * sigma ** 2))
    return (g / g.sum()).astype(np.float32)


def _filter(x_BHWC, window_K):
    """Separable valid filtering of every channel with ``window_K`` along H then W."""
    c = x_BHWC.shape[-1]
    k = window_K.shape[0]
    kh = jnp.tile(jnp.asarray(window_K).reshape(k, 1, 1, 1), (1, 1, 1, c))
    kw = jnp.tile(jnp.asarray(window_K).reshape(1, k, 1, 1), (1, 1, 1, c))
    dn = ("NHWC", "HWIO", "NHWC")
    x = jax.lax.conv_general_dilated(x_BHWC, kh, (1, 1), "VALID", dimension_numbers=dn,
                                     feature_group_count=c, precision=jax.lax.Precision.HIGHEST)
    return jax.lax.conv_general_dilated(x, kw, (1, 1), "VALID", dimension_numbers=dn,
                                        feature_group_count=c, precision=jax.lax.Precision.HIGHEST)


def ssim(x_BHWC, y_BHWC, data_range: float = 1.0, window_size: int = 11, sigma: float = 1.5,
         k1: float = 0.01, k2: float = 0.03):
    """Per-image mean SSIM ``(B,)``. Raises ValueError if the images are smaller than the window."""
    x = jnp.asarray(x_BHWC, jnp.float32)
    y = jnp.asarray(y_BHWC, jnp.float32)
    if x.shape != y.shape or x.ndim != 4:
        raise ValueError(f"ssim: expected two (B, H, W, C) arrays of one shape, got {x.shape}, {y.shape}")
    if x.shape[1] < window_size or x.shape[2] < window_size:
        raise ValueError(f"ssim: images {x.shape[1]}x{x.shape[2]} are smaller than the {window_size}-pixel window")
    win = gaussian_window(window_size, sigma)
    c1 = (k1 * data_range) ** 2
    c2 = (k2 * data_range) ** 2
    mu_x, mu_y = _filter(x, win), _filter(y, win)
    sxx = _filter(x * x, win) - mu_x ** 2
    syy = _filter(y * y, win) - mu_y ** 2
    sxy = _filter(x * y, win) - mu_x * mu_y
    num = (2 * mu_x * mu_y + c1) * (2 * sxy + c2)
    den = (mu_x ** 2 + mu_y ** 2 + c1) * (sxx + syy + c2)
    return jnp.mean(num / den, axis=(1, 2, 3))


def codebook_usage(tokens, codebook_size: int) -> dict:
    """Fraction of the codebook used by ``tokens`` (any shape) and the perplexity
    ``exp(H)`` of their empirical distribution (equals the number of codes if used uniformly)."""
    flat = np.asarray(tokens).reshape(-1).astype(np.int64)
    counts = np.bincount(flat, minlength=codebook_size)
    p = counts[counts > 0] / flat.size
    entropy = float(-(p * np.log(p)).sum())
    return {"codes_used": int((counts > 0).sum()), "fraction_used": float((counts > 0).sum() / codebook_size),
            "perplexity": float(np.exp(entropy)), "num_tokens": int(flat.size)}
