"""Pictures: image strips and grids as PNG, and GIF animations (Pillow)."""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np


def to_uint8(image) -> np.ndarray:
    """``(..., H, W, 3)`` float in ``[0, 1]`` or uint8 -> uint8."""
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return image
    return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)


def to_float01(image) -> np.ndarray:
    """``(..., H, W, 3)`` uint8 or float -> float32 in ``[0, 1]`` (uint8 divided by 255)."""
    image = np.asarray(image)
    return image.astype(np.float32) / 255.0 if image.dtype == np.uint8 else image.astype(np.float32)


def image_grid(rows: Sequence[Sequence[np.ndarray]], pad: int = 2, background: int = 255) -> np.ndarray:
    """Tiles rows of equally sized ``(H, W, 3)`` images into one uint8 image with ``pad`` pixels between."""
    rows = [[to_uint8(im) for im in row] for row in rows]
    if not rows or not rows[0]:
        raise ValueError("image_grid needs at least one image")
    height, width = rows[0][0].shape[:2]
    for row in rows:
        for im in row:
            if im.shape != (height, width, 3):
                raise ValueError(f"all images must be {(height, width, 3)}, got {im.shape}")
    n_cols = max(len(r) for r in rows)
    out = np.full((len(rows) * (height + pad) + pad, n_cols * (width + pad) + pad, 3), background, np.uint8)
    for i, row in enumerate(rows):
        for j, im in enumerate(row):
            y, x = pad + i * (height + pad), pad + j * (width + pad)
            out[y : y + height, x : x + width] = im
    return out


def save_png(path: str, image) -> str:
    from PIL import Image

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    Image.fromarray(to_uint8(image)).save(path)
    return path


def save_gif(path: str, frames, fps: float = 8.0) -> str:
    """Writes ``(T, H, W, 3)`` frames as a looping GIF."""
    from PIL import Image

    frames = to_uint8(frames)
    if frames.ndim != 4 or frames.shape[0] == 0:
        raise ValueError(f"save_gif needs (T, H, W, 3) frames, got {frames.shape}")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return path
