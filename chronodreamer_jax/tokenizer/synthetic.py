"""Synthetic training frames for the tokenizer until the simulation dataset exists (numpy only).

Dimension keys: N = frames, H/W = image height/width.

- ``rgb_frames``: tabletop-like ego views: a wall, a yellow table plane in perspective, coloured
  boxes (shaded prisms), cylinders and a capsule-link robot arm entering from an image edge, at
  random poses, with soft contact shadows; rendered at 2x and box-filtered (anti-aliased edges
  like a rasterizer with multisampling).
- ``splat_frames``: contact-splat-like frames: black background, a few clusters of contacts,
  each an isotropic Gaussian of radius ``r = r_min + (r_max - r_min) (m / m_max)^gamma`` with the
  paper's colour code (R = force magnitude, G/B = image-plane force direction) and depth weight.
  Half the frames use the paper's per-pixel normalization ``sum(w c) / sum(w)`` inside each
  cropped kernel window (flat discs, blended where they overlap), half plain Gaussian falloff
  ``min(1, sum(w c))`` (soft blobs), so the tokenizer sees both hard and soft splat edges.

Both return uint8 ``(N, H, W, 3)`` and are deterministic: frame ``i`` of seed ``s`` depends only on
``(s, i)``, not on ``N``.
"""

from __future__ import annotations

import numpy as np

_OBJECT_COLOURS = np.array([
    [0.85, 0.15, 0.12], [0.15, 0.45, 0.85], [0.15, 0.70, 0.25], [0.90, 0.50, 0.10],
    [0.55, 0.25, 0.75], [0.95, 0.95, 0.95], [0.20, 0.20, 0.22], [0.10, 0.75, 0.75],
    [0.80, 0.10, 0.50], [0.60, 0.40, 0.20],
], dtype=np.float32)


def _convex_mask(xx, yy, pts):
    """Pixels inside the convex polygon ``pts (K, 2)`` (either orientation)."""
    pts = np.asarray(pts, np.float32)
    nxt = np.roll(pts, -1, axis=0)
    cross = [(b[0] - a[0]) * (yy - a[1]) - (b[1] - a[1]) * (xx - a[0]) for a, b in zip(pts, nxt)]
    cross = np.stack(cross)
    return np.all(cross >= 0, axis=0) | np.all(cross <= 0, axis=0)


def _segment_dist(xx, yy, p0, p1):
    d = np.asarray(p1, np.float32) - np.asarray(p0, np.float32)
    t = ((xx - p0[0]) * d[0] + (yy - p0[1]) * d[1]) / max(float(d @ d), 1e-9)
    t = np.clip(t, 0.0, 1.0)
    return np.hypot(xx - (p0[0] + t * d[0]), yy - (p0[1] + t * d[1]))


def _paint(img, mask, colour):
    img[mask] = colour


def _shadow(img, xx, yy, cx, cy, rx, ry, strength):
    r2 = ((xx - cx) / rx) ** 2 + ((yy - cy) / ry) ** 2
    img *= (1.0 - strength * np.exp(-2.0 * r2))[..., None]


def _draw_box(img, xx, yy, rng, cx, cy, scale):
    w, d = rng.uniform(0.06, 0.16, size=2) * scale
    height = rng.uniform(0.04, 0.14) * scale
    theta = rng.uniform(0, np.pi)
    colour = _OBJECT_COLOURS[rng.integers(len(_OBJECT_COLOURS))]
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]], np.float32)
    corners = (np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float32) * [w / 2, d / 2 * 0.6]) @ rot.T
    bottom = corners + [cx, cy]
    top = bottom - [0.0, height]
    _shadow(img, xx, yy, cx + 0.02 * scale, cy + 0.01, w * 0.8, d * 0.5, 0.35)
    # Side faces back to front (by mean image y), shaded by the face's outward normal.
    faces = []
    for k in range(4):
        a, b = k, (k + 1) % 4
        quad = [bottom[a], bottom[b], top[b], top[a]]
        normal = np.array([bottom[b][1] - bottom[a][1], -(bottom[b][0] - bottom[a][0])])
        faces.append((np.mean([p[1] for p in quad]), quad, normal))
    for _, quad, normal in sorted(faces, key=lambda f: f[0]):
        n = normal / (np.linalg.norm(normal) + 1e-9)
        shade = 0.55 + 0.3 * abs(n[0])
        _paint(img, _convex_mask(xx, yy, quad), colour * shade)
    _paint(img, _convex_mask(xx, yy, top), np.minimum(colour * 1.1 + 0.05, 1.0))


def _draw_cylinder(img, xx, yy, rng, cx, cy, scale):
    r = rng.uniform(0.03, 0.08) * scale
    height = rng.uniform(0.06, 0.22) * scale
    ry = r * 0.45
    colour = _OBJECT_COLOURS[rng.integers(len(_OBJECT_COLOURS))]
    _shadow(img, xx, yy, cx + 0.015 * scale, cy, r * 1.3, ry * 1.5, 0.35)
    body = (np.abs(xx - cx) <= r) & (yy <= cy) & (yy >= cy - height)
    bottom = ((xx - cx) / r) ** 2 + ((yy - cy) / ry) ** 2 <= 1.0
    shade = 0.55 + 0.45 * np.cos(np.clip((xx - cx) / r, -1, 1) * 1.3 - 0.4)
    mask = body | bottom
    img[mask] = colour * shade[mask][:, None]
    top = ((xx - cx) / r) ** 2 + ((yy - cy + height) / ry) ** 2 <= 1.0
    _paint(img, top, np.minimum(colour * 1.15 + 0.05, 1.0))


def _draw_arm(img, xx, yy, rng, scale):
    """A chain of 2-3 capsule links from an image edge, with joint discs and a two-finger gripper."""
    side = rng.integers(3)  # 0 bottom, 1 left, 2 right
    start = {0: [rng.uniform(0.3, 0.7), 1.05], 1: [-0.05, rng.uniform(0.5, 0.9)],
             2: [1.05, rng.uniform(0.5, 0.9)]}[int(side)]
    heading = {0: -np.pi / 2, 1: 0.0, 2: np.pi}[int(side)] + rng.uniform(-0.6, 0.6)
    link_colour = np.array([[0.92, 0.92, 0.92], [0.95, 0.55, 0.10], [0.35, 0.35, 0.40]], np.float32)[rng.integers(3)]
    joint_colour = np.array([0.25, 0.25, 0.28], np.float32)
    p = np.array(start, np.float32)
    radius = rng.uniform(0.03, 0.05) * scale
    for _ in range(int(rng.integers(2, 4))):
        length = rng.uniform(0.15, 0.3) * scale
        q = p + length * np.array([np.cos(heading), np.sin(heading)], np.float32)
        dist = _segment_dist(xx, yy, p, q)
        shade = 0.75 + 0.25 * np.clip(1.0 - dist / radius, 0, 1)
        mask = dist <= radius
        img[mask] = link_colour * shade[mask][:, None]
        _paint(img, np.hypot(xx - p[0], yy - p[1]) <= radius * 0.6, joint_colour)
        p, heading, radius = q, heading + rng.uniform(-1.0, 1.0), radius * 0.85
    _paint(img, np.hypot(xx - p[0], yy - p[1]) <= radius * 0.7, joint_colour)
    normal = np.array([-np.sin(heading), np.cos(heading)], np.float32)
    fwd = np.array([np.cos(heading), np.sin(heading)], np.float32)
    opening = rng.uniform(0.3, 1.0) * radius
    for sgn in (-1, 1):
        base = p + sgn * opening * normal
        _paint(img, _segment_dist(xx, yy, base, base + fwd * radius * 2.0) <= radius * 0.3, joint_colour)


def render_rgb(rng: np.random.Generator, size: int) -> np.ndarray:
    """One tabletop-like frame ``(size, size, 3)`` uint8."""
    ss = 2 * size
    c = (np.arange(ss, dtype=np.float32) + 0.5) / ss
    xx, yy = np.meshgrid(c, c)
    wall = np.array([0.55, 0.6, 0.68], np.float32) * rng.uniform(0.7, 1.1)
    img = np.broadcast_to(wall, (ss, ss, 3)).copy()
    img *= (0.85 + 0.15 * yy)[..., None]
    horizon = rng.uniform(0.1, 0.35)
    spread = rng.uniform(0.0, 0.3)
    table = [[0.15 - spread, horizon], [0.85 + spread, horizon], [1.6, 1.05], [-0.6, 1.05]]
    yellow = np.array([0.93, 0.80, 0.25], np.float32) * rng.uniform(0.85, 1.05)
    mask = _convex_mask(xx, yy, table)
    light = 0.8 + 0.25 * np.exp(-((xx - rng.uniform(0.2, 0.8)) ** 2 + (yy - rng.uniform(0.4, 0.9)) ** 2) / 0.15)
    img[mask] = np.clip(yellow * light[mask][:, None], 0, 1)
    edge = mask & (yy < horizon + 0.012)
    img[edge] = yellow * 0.6
    objects = []
    for _ in range(int(rng.integers(1, 5))):
        cy = rng.uniform(horizon + 0.12, 0.95)
        scale = 0.6 + 0.8 * (cy - horizon) / (1.0 - horizon)  # nearer (lower) objects look larger
        objects.append((cy, rng.uniform(0.1, 0.9), scale, int(rng.integers(2))))
    for cy, cx, scale, kind in sorted(objects):
        (_draw_box if kind == 0 else _draw_cylinder)(img, xx, yy, rng, cx, cy, scale)
    if rng.uniform() < 0.8:
        _draw_arm(img, xx, yy, rng, 1.0)
    img = img.reshape(size, 2, size, 2, 3).mean(axis=(1, 3))
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)


def render_splat(rng: np.random.Generator, size: int) -> np.ndarray:
    """One contact-splat-like frame ``(size, size, 3)`` uint8 (see the module docstring)."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    acc = np.zeros((size, size, 3), np.float32)
    weight = np.zeros((size, size), np.float32)
    normalized = rng.uniform() < 0.5
    r_min, r_max, gamma, tau = 0.02 * size, 0.1 * size, rng.uniform(1.0, 2.0), 1.0
    n_clusters = int(rng.integers(0, 5)) if rng.uniform() < 0.9 else 0
    for _ in range(n_clusters):
        centre = rng.uniform(0.1, 0.9, size=2) * size
        direction = rng.uniform(0, 2 * np.pi)
        along = np.array([np.cos(direction), np.sin(direction)]) * rng.uniform(0, 0.15) * size
        mag = rng.uniform(0.05, 1.0)
        angle = rng.uniform(0, 2 * np.pi)
        depth = rng.uniform(0.3, 1.5)
        for t in np.linspace(-0.5, 0.5, int(rng.integers(1, 6))):
            m = np.clip(mag * rng.uniform(0.7, 1.3), 0.0, 1.0)
            a = angle + rng.normal(0, 0.2)
            colour = np.array([m, (np.cos(a) + 1) / 2, (np.sin(a) + 1) / 2], np.float32)
            u, v = np.round(centre + t * along)
            r = r_min + (r_max - r_min) * m ** gamma
            d2 = (xx - u) ** 2 + (yy - v) ** 2
            k = np.exp(-d2 / (2.0 * (r / 3.0) ** 2)) * (d2 <= r * r) * np.exp(-depth / tau)
            acc += k[..., None] * colour
            weight += k
    if normalized:
        img = np.where(weight[..., None] > 0, acc / np.maximum(weight, 1e-12)[..., None], 0.0)
    else:
        img = np.minimum(acc / np.exp(-0.3 / tau), 1.0)  # the nearest contact reaches full colour
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)


def rgb_frames(n: int, size: int = 64, seed: int = 0) -> np.ndarray:
    """``n`` tabletop-like frames ``(n, size, size, 3)`` uint8; frame i depends on (seed, i) only."""
    return np.stack([render_rgb(np.random.default_rng([seed, i, 0]), size) for i in range(n)]) if n else \
        np.zeros((0, size, size, 3), np.uint8)


def splat_frames(n: int, size: int = 64, seed: int = 0) -> np.ndarray:
    """``n`` contact-splat-like frames ``(n, size, size, 3)`` uint8; frame i depends on (seed, i) only."""
    return np.stack([render_splat(np.random.default_rng([seed, i, 1]), size) for i in range(n)]) if n else \
        np.zeros((0, size, size, 3), np.uint8)
