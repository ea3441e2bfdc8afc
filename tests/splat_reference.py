"""A plain NumPy loop reference of the contact splat, written from the paper's equations.

Float64 throughout, one contact and one pixel at a time: slow and obviously right. Used by the
tests and by ``bench/bench_splat.py`` as the baseline.
"""

import math

import numpy as np


def render_contact_splat_reference(points, forces, valid, position, R_cw, fx, fy, cx, cy, cfg):
    """``(N,3), (N,3), (N,)`` contacts and one camera -> ``(H, W, 3)`` float64 image."""
    height, width = cfg.height, cfg.width
    numerator = np.zeros((height, width, 3))
    weight_sum = np.zeros((height, width))
    R_cw = np.asarray(R_cw, np.float64)
    c = np.asarray(position, np.float64)
    for p, f, ok in zip(np.asarray(points, np.float64), np.asarray(forces, np.float64), valid):
        if not ok or not (np.all(np.isfinite(p)) and np.all(np.isfinite(f))):
            continue
        X, Y, Z = R_cw @ (p - c)
        if X < cfg.x_min:
            continue
        u = cx - fx * Y / X
        v = cy - fy * Z / X
        m = math.sqrt(float(f @ f))
        t_mag = min(m, cfg.m_max) / cfg.m_max
        red = t_mag
        if m > 0:
            seg = cfg.seg_len_min + (cfg.seg_len_max - cfg.seg_len_min) * t_mag
            end = p + (seg / m) * f
            Xe, Ye, Ze = R_cw @ (end - c)
            if Xe < cfg.x_min:  # clip the segment to the near plane
                a = (X - cfg.x_min) / (X - Xe)
                Xe, Ye, Ze = np.array([X, Y, Z]) + a * (np.array([Xe, Ye, Ze]) - np.array([X, Y, Z]))
            du = (cx - fx * Ye / Xe) - u
            dv = (cy - fy * Ze / Xe) - v
            length = math.hypot(du, dv)
        else:
            length = 0.0
        if length > 1e-6:
            green, blue = (du / length + 1) / 2, (dv / length + 1) / 2
        else:
            green = blue = 0.5
        radius = cfg.r_min + (cfg.r_max - cfg.r_min) * t_mag**cfg.gamma
        sigma = radius / 3.0
        w_depth = math.exp(-X / cfg.tau_depth)
        uc, vc = math.floor(u + 0.5), math.floor(v + 0.5)
        reach = int(math.ceil(radius))
        for dvv in range(-reach, reach + 1):
            for duu in range(-reach, reach + 1):
                if duu * duu + dvv * dvv > radius * radius:
                    continue
                row, col = vc + dvv, uc + duu
                if not (0 <= row < height and 0 <= col < width):
                    continue
                w = w_depth * math.exp(-(duu * duu + dvv * dvv) / (2 * sigma * sigma))
                numerator[row, col] += w * np.array([red, green, blue])
                weight_sum[row, col] += w
    out = np.zeros((height, width, 3))
    mask = weight_sum > 0
    out[mask] = numerator[mask] / weight_sum[mask][:, None]
    return out
