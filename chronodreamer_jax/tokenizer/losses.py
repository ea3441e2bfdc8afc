"""Training losses of the tokenizer: L1 + L2 reconstruction, an image-gradient L1, entropy term.

Dimension keys: B = batch, H/W = image height/width, h/w = token grid, Z = latent channels.

- L1 and L2 (MSE) on pixels in [0, 1]: L2 is what PSNR measures; L1 keeps small errors from
  being ignored once MSE is low (the pair is the Cosmos tokenizer's first training stage).
- ``grad``: L1 between finite-difference image gradients of reconstruction and target. Pixel
  losses favour blurry edges; the gradient term pushes for sharp box and splat borders, the
  detail a world model needs for contact. (Perceptual losses need pretrained networks, which
  we cannot download.)
- ``entropy``: the paper's optional codebook-usage regularizer (``fsq.entropy_loss``), off by
  default.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from chronodreamer_jax.tokenizer import fsq
from chronodreamer_jax.tokenizer.model import TokenizerConfig, reconstruct


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Loss weights (hashable). ``entropy`` switches the entropy regularizer on."""

    l1: float = 1.0
    l2: float = 1.0
    grad: float = 0.0
    entropy: bool = False
    entropy_weight: float = 0.01
    alpha_sample: float = 1.0
    alpha_batch: float = 1.0
    entropy_temperature: float = 0.1

    @classmethod
    def from_dict(cls, data: dict) -> "LossConfig":
        return cls(**data)


def image_gradient_l1(recon_BHWC, target_BHWC):
    """Mean L1 distance between horizontal and vertical finite differences of two images."""
    def diffs(x):
        return x[:, 1:, :, :] - x[:, :-1, :, :], x[:, :, 1:, :] - x[:, :, :-1, :]
    (ry, rx), (ty, tx) = diffs(recon_BHWC), diffs(target_BHWC)
    return 0.5 * (jnp.mean(jnp.abs(ry - ty)) + jnp.mean(jnp.abs(rx - tx)))


def tokenizer_loss(params, cfg: TokenizerConfig, loss_cfg: LossConfig, images01_BHW3):
    """Total loss and a dict of its terms for float images in [0, 1]."""
    recon, z_BhwZ = reconstruct(params, cfg, images01_BHW3)
    err = recon - images01_BHW3
    l1 = jnp.mean(jnp.abs(err))
    l2 = jnp.mean(jnp.square(err))
    total = loss_cfg.l1 * l1 + loss_cfg.l2 * l2
    metrics = {"l1": l1, "l2": l2, "psnr": -10.0 * jnp.log10(jnp.mean(jnp.square(jnp.clip(recon, 0, 1) - images01_BHW3)) + 1e-10)}
    if loss_cfg.grad:
        g = image_gradient_l1(recon, images01_BHW3)
        total = total + loss_cfg.grad * g
        metrics["grad_l1"] = g
    if loss_cfg.entropy:
        h_sample, h_batch = fsq.entropy_terms(z_BhwZ, cfg.levels, loss_cfg.entropy_temperature)
        ent = loss_cfg.alpha_sample * h_sample - loss_cfg.alpha_batch * h_batch
        total = total + loss_cfg.entropy_weight * ent
        metrics.update(entropy=ent, h_sample=h_sample, h_batch=h_batch)
    metrics["loss"] = total
    return total, metrics
