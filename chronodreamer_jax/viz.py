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


def labelled_image_grid(rows: Sequence[Sequence], *, row_labels: Sequence[str],
                        column_labels: Sequence[str] | None = None, title: str = "", scale: int = 1,
                        pad: int = 2) -> np.ndarray:
    """Rows of equally sized ``(H, W, 3)`` images, each row named on its left, as one uint8 image.

    A cell may be ``None`` (left blank: a row that starts later in time, e.g. predictions beside
    their prompt). ``column_labels`` (optional) head the columns, ``title`` the whole picture.
    ``scale`` enlarges each image by nearest-neighbour repetition (64 x 64 frames are hard to read
    at their own size). The background is white and the text black (Pillow's default font).
    Raises ValueError for no image, a label count that does not match, images of different shapes
    or ``scale`` < 1."""
    from PIL import Image, ImageDraw, ImageFont

    if scale < 1:
        raise ValueError(f"scale must be >= 1, got {scale}")
    if len(row_labels) != len(rows):
        raise ValueError(f"{len(row_labels)} row labels for {len(rows)} rows")
    cells = [[None if im is None else to_uint8(im) for im in row] for row in rows]
    images = [im for row in cells for im in row if im is not None]
    if not images:
        raise ValueError("labelled_image_grid needs at least one image")
    shape = images[0].shape
    if len(shape) != 3 or shape[2] != 3 or any(im.shape != shape for im in images):
        raise ValueError(f"all images must be {shape} (H, W, 3), got {sorted({im.shape for im in images})}")
    n_cols = max(len(row) for row in cells)
    if column_labels is not None and len(column_labels) != n_cols:
        raise ValueError(f"{len(column_labels)} column labels for {n_cols} columns")
    font = ImageFont.load_default(size=12)
    measure = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    text_w = lambda text: int(np.ceil(measure.textlength(text, font=font)))  # noqa: E731
    height, width = shape[0] * scale, shape[1] * scale
    left = max([text_w(label) for label in row_labels] + [0]) + 8
    top = (20 if title else 0) + (16 if column_labels is not None else 0) + pad
    img = Image.new("RGB", (left + n_cols * (width + pad), top + len(cells) * (height + pad)), "white")
    draw = ImageDraw.Draw(img)
    if title:
        draw.text((4, 3), title, fill="black", font=font)
    if column_labels is not None:
        for j, label in enumerate(column_labels):
            x = left + j * (width + pad) + max(0, (width - text_w(label)) // 2)
            draw.text((x, top - 16), label, fill="black", font=font)
    for i, (label, row) in enumerate(zip(row_labels, cells)):
        y = top + i * (height + pad)
        draw.text((4, y + height // 2 - 7), label, fill="black", font=font)
        for j, im in enumerate(row):
            if im is not None:
                big = np.repeat(np.repeat(im, scale, axis=0), scale, axis=1)
                img.paste(Image.fromarray(big), (left + j * (width + pad), y))
    return np.asarray(img)


def lit_frames_first(splats) -> np.ndarray:
    """``(N, H, W, 3)`` splat frames -> ``(N,)`` frame order, the most lit first (ties in frame
    order), so a picture shows splats rather than empty frames. The sums are taken in int64: the
    negated sum of uint8 frames would wrap around and put the empty frames first."""
    lit = np.asarray(splats).reshape(len(splats), -1).sum(axis=1, dtype=np.int64)
    return np.argsort(-lit, kind="stable")


def reconstruction_grid(originals: dict, recons: dict, count: int, *, title: str = "") -> np.ndarray:
    """A tokenizer's reconstructions under their originals, as one labelled uint8 image.

    ``originals`` / ``recons``: ``{kind: (N, H, W, 3)}`` (uint8 or float in [0, 1]; reconstructions
    are clipped), the same kinds; ``count`` frames of each kind, a row of originals over a row of
    reconstructions per kind. Frames under 128 pixels wide are enlarged by a whole factor to about
    that. Raises ValueError for kinds that differ or ``count`` < 1."""
    if set(originals) != set(recons) or not originals:
        raise ValueError(f"originals and reconstructions of the same kinds needed, got {sorted(originals)} "
                         f"and {sorted(recons)}")
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    rows, labels = [], []
    for kind in originals:
        n = min(count, len(originals[kind]), len(recons[kind]))
        rows += [list(originals[kind][:n]), list(np.clip(to_float01(recons[kind][:n]), 0.0, 1.0))]
        labels += [f"{kind}, original", f"{kind}, decoded"]
    width = to_uint8(rows[0][0]).shape[1]
    return labelled_image_grid(rows, row_labels=labels, title=title, scale=max(1, 128 // width))


def rollout_figure(prompt_rgb, prompt_splat, true_rgb, pred_rgb, true_splat, pred_splat, *, title: str = "",
                   scale: int = 2) -> np.ndarray:
    """One rollout as the paper draws it: time left to right, the simulator's frames above the model's.

    ``prompt_*``: ``(T_h, H, W, 3)`` history frames; ``true_*`` / ``pred_*``: ``(T_f, H, W, 3)`` future
    frames of the simulator and of the model (uint8 or float in [0, 1]). Four rows: ego RGB of the
    simulator (prompt, then its future), the predicted RGB (blank under the prompt), the contact
    splats of the simulator and the predicted ones; columns ``prompt 1..T_h`` and ``future 1..T_f``.
    Returns a uint8 image (``labelled_image_grid``)."""
    t_h, t_f = len(prompt_rgb), len(true_rgb)
    if len(prompt_splat) != t_h or not len(pred_rgb) == len(true_splat) == len(pred_splat) == t_f:
        raise ValueError(f"rollout_figure needs {t_h} prompt and {t_f} future frames of each kind, got "
                         f"{len(prompt_splat)} prompt splats and {len(pred_rgb)} / {len(true_splat)} / "
                         f"{len(pred_splat)} predicted RGB / true / predicted splats")
    blank = [None] * t_h
    rows = [list(prompt_rgb) + list(true_rgb), blank + list(pred_rgb),
            list(prompt_splat) + list(true_splat), blank + list(pred_splat)]
    labels = ["RGB, simulator", "RGB, predicted", "contact, simulator", "contact, predicted"]
    columns = [f"prompt {k + 1}" for k in range(t_h)] + [f"future {k + 1}" for k in range(t_f)]
    return labelled_image_grid(rows, row_labels=labels, column_labels=columns, title=title, scale=scale)


def rollout_gif_frames(prompt_rgb, prompt_splat, true_rgb, pred_rgb, true_splat, pred_splat, *,
                       title: str = "", scale: int = 2) -> np.ndarray:
    """The same rollout as ``(T_h + T_f, H', W', 3)`` uint8 animation frames, one per time step.

    Each frame holds the simulator's and the model's RGB and contact splat side by side (the
    model's cells blank during the prompt), headed by ``title`` and the step ("prompt k" or
    "future k"). Arguments as ``rollout_figure``."""
    t_h, t_f = len(prompt_rgb), len(true_rgb)
    columns = ["RGB, simulator", "RGB, predicted", "contact, simulator", "contact, predicted"]
    frames = []
    for t in range(t_h + t_f):
        if t < t_h:
            row, step = [prompt_rgb[t], None, prompt_splat[t], None], f"prompt {t + 1}"
        else:
            k = t - t_h
            row, step = [true_rgb[k], pred_rgb[k], true_splat[k], pred_splat[k]], f"future {k + 1}"
        frames.append(labelled_image_grid([row], row_labels=[""], column_labels=columns,
                                          title=f"{title}: {step}" if title else step, scale=scale))
    return np.stack(frames)


def judged_candidates_figure(history_rgb, pred_splat, score, unsafe, *, oracle=None, pred_rgb=None,
                             threshold=None, title: str = "", scale: int = 2) -> np.ndarray:
    """One planning round as its judge saw it: the history, then a row per candidate with its verdict.

    ``history_rgb`` ``(T_h, H, W, 3)`` the frames the rollout was prompted with; ``pred_splat``
    (and ``pred_rgb``, optional, placed before the splats) ``(N, T_f, H, W, 3)`` each candidate's
    predicted frames; ``score`` / ``unsafe`` ``(N,)`` the judge's score and verdict; ``oracle``
    ``(N,)`` bool (optional): whether the candidate really hits an object (MJX replay);
    ``threshold`` (optional) the judge's, put in the history row's label. Each candidate's row
    label reads ``#i score reject|accept`` and, with the oracle, ``hits`` or ``clear``. Returns a
    uint8 image (``labelled_image_grid``); raises ValueError for counts that disagree."""
    pred_splat = np.asarray(pred_splat)
    n = len(pred_splat)
    score, unsafe = np.asarray(score, np.float64).reshape(-1), np.asarray(unsafe, bool).reshape(-1)
    if len(score) != n or len(unsafe) != n or (oracle is not None and len(oracle) != n) or (
            pred_rgb is not None and len(pred_rgb) != n):
        raise ValueError(f"judged_candidates_figure: {n} candidates' splats but {len(score)} scores, "
                         f"{len(unsafe)} verdicts" + ("" if oracle is None else f", {len(oracle)} oracle labels")
                         + ("" if pred_rgb is None else f", {len(pred_rgb)} candidates' RGB"))
    t_f = pred_splat.shape[1]
    rows = [list(history_rgb)]
    labels = ["history" + ("" if threshold is None else f" (threshold {threshold:.4g})")]
    for i in range(n):
        label = f"#{i} {score[i]:.4g} {'reject' if unsafe[i] else 'accept'}"
        if oracle is not None:
            label += ", hits" if oracle[i] else ", clear"
        rows.append(([] if pred_rgb is None else list(pred_rgb[i])) + list(pred_splat[i]))
        labels.append(label)
    # The history row has other frames than the candidates' columns: the layout goes in the title.
    shown = ("predicted RGB, then " if pred_rgb is not None else "") + f"predicted contact, future frames 1-{t_f}"
    return labelled_image_grid(rows, row_labels=labels, title=f"{title}: {shown}" if title else shown, scale=scale)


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


# Margins of render_line_charts' plot area inside each panel, in pixels: left (the y labels),
# right, top (the panel's title), bottom (the x labels).
CHART_MARGINS = (64, 12, 22, 30)
# Line colours of render_line_charts, in order (the "tab10" colours, readable on white).
CHART_COLOURS = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
                 (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207))


def _tick_label(value: float) -> str:
    if value == 0:
        return "0"
    if abs(value) >= 1e4 or abs(value) < 1e-3:
        return f"{value:.2e}"
    return f"{value:.4g}"


def _nice_ticks(lo: float, hi: float, count: int = 5) -> np.ndarray:
    """Round tick values inside ``[lo, hi]``: the multiples of 1, 2 or 5 times a power of ten
    whose number in the range is closest to ``count`` (the wider step on a tie)."""
    power = 10.0 ** np.floor(np.log10(hi - lo))
    best = None
    for step in sorted((m * power * 10.0 ** e for e in (-2, -1, 0) for m in (1.0, 2.0, 5.0)), reverse=True):
        ticks = np.arange(np.ceil(lo / step - 1e-9) * step, hi + step * 1e-9, step)
        if best is None or abs(len(ticks) - count) < abs(len(best[1]) - count):
            best = (step, ticks)
    step, ticks = best
    return np.where(np.abs(ticks) < step * 1e-9, 0.0, ticks)


def _panel_range(series) -> tuple:
    """``(x_lo, x_hi, y_lo, y_hi)`` over the finite points of a panel's series, padded so that a
    flat series or a single point still gets an axis; None when no point is finite."""
    xs = np.concatenate([x[np.isfinite(y)] for x, y in series.values()] or [np.zeros(0)])
    ys = np.concatenate([y[np.isfinite(y)] for _, y in series.values()] or [np.zeros(0)])
    if xs.size == 0:
        return None
    x_lo, x_hi, y_lo, y_hi = float(xs.min()), float(xs.max()), float(ys.min()), float(ys.max())
    if x_hi == x_lo:
        x_lo, x_hi = x_lo - 0.5, x_hi + 0.5
    pad = 0.05 * (y_hi - y_lo) if y_hi > y_lo else max(abs(y_lo) * 0.05, 0.5)
    return x_lo, x_hi, y_lo - pad, y_hi + pad


def _series_runs(x: np.ndarray, y: np.ndarray):
    """``(x, y)`` of each run of consecutive finite ``y`` values."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], np.isfinite(y).astype(np.int8), [0]])))
    return [(x[a:b], y[a:b]) for a, b in zip(edges[::2], edges[1::2])]


def _draw_chart_panel(draw, box, name: str, series: dict, fonts) -> None:
    """One panel of ``render_line_charts``: title, frame, grid, lines and legend inside
    ``box = (x0, y0, x1, y1)``, the plot area in image pixels."""
    font, small = fonts
    x0, y0, x1, y1 = box
    draw.text((x0, y0 - CHART_MARGINS[2] + 4), name, fill="black", font=font)
    draw.rectangle([x0, y0, x1, y1], outline=(160, 160, 160))
    pixels = []  # the lines every few pixels, for placing the legend where it hides the least
    bounds = _panel_range(series)
    if bounds is None:
        draw.text((x0 + 10, (y0 + y1) // 2), "no finite values", fill=(120, 120, 120), font=small)
    else:
        xl, xh, yl, yh = bounds

        def to_px(x, y):
            return (x0 + (x - xl) / (xh - xl) * (x1 - x0), y1 - (y - yl) / (yh - yl) * (y1 - y0))

        for yv in _nice_ticks(yl, yh):
            yp = to_px(xl, yv)[1]
            draw.line([(x0 + 1, yp), (x1 - 1, yp)], fill=(232, 232, 232))
            draw.text((x0 - CHART_MARGINS[0] + 4, yp - 6), _tick_label(float(yv)), fill=(90, 90, 90), font=small)
        for xv in _nice_ticks(xl, xh):
            xp, label = to_px(xv, yl)[0], _tick_label(float(xv))
            draw.line([(xp, y1), (xp, y1 + 3)], fill=(160, 160, 160))
            draw.text((xp - 3 * len(label), y1 + 5), label, fill=(90, 90, 90), font=small)
        for j, (x, y) in enumerate(series.values()):
            colour = CHART_COLOURS[j % len(CHART_COLOURS)]
            for xs, ys in _series_runs(x, y):  # a NaN breaks the line; a lone point is a dot
                points = [to_px(a, b) for a, b in zip(xs, ys)]
                for (a0, b0), (a1, b1) in zip(points, points[1:] or points):
                    n = int(max(abs(a1 - a0), abs(b1 - b0)) // 4) + 1
                    pixels += [(a0 + (a1 - a0) * t, b0 + (b1 - b0) * t) for t in np.linspace(0.0, 1.0, n + 1)]
                if len(points) == 1:
                    (a, b), = points
                    draw.ellipse([a - 2, b - 2, a + 2, b + 2], fill=colour)
                else:
                    draw.line(points, fill=colour, width=2)
    # The legend in the corner of the plot area that hides the least of the lines.
    width, height = 22 + 7 * max(len(label[:24]) for label in series), 6 + 14 * len(series)
    corners = ((x1 - width - 4, y0 + 4), (x1 - width - 4, y1 - height - 4), (x0 + 4, y0 + 4),
               (x0 + 4, y1 - height - 4))
    hidden = [sum(cx <= a <= cx + width and cy <= b <= cy + height for a, b in pixels) for cx, cy in corners]
    cx, cy = corners[int(np.argmin(hidden))]
    draw.rectangle([cx, cy, cx + width, cy + height], fill="white", outline=(210, 210, 210))
    for j, label in enumerate(series):
        ly = cy + 3 + 14 * j
        draw.rectangle([cx + 5, ly + 3, cx + 15, ly + 11], fill=CHART_COLOURS[j % len(CHART_COLOURS)])
        draw.text((cx + 20, ly), label[:24], fill="black", font=small)


def render_line_charts(panels, *, title: str = "", columns: int = 2, panel_width: int = 440,
                       panel_height: int = 240) -> np.ndarray:
    """Line charts, e.g. of training metrics, as one ``(H, W, 3)`` uint8 image (white background).

    ``panels``: ``{panel title: {series name: (x (N,), y (N,))}}``, drawn left to right and top to
    bottom, ``columns`` panels a row (plot areas inside ``CHART_MARGINS``). Each panel scales its
    axes to its own finite points (about 5 round grid values a side) and draws each series as a
    line in ``CHART_COLOURS`` order, with a legend in the corner that hides the least of them. A
    non-finite ``y`` breaks the line there (a diverged loss shows as a gap, not as a spike to the
    axis); a panel with no finite point says so. Raises ValueError for no panels, a panel without
    series, ``x`` and ``y`` of different lengths or not 1-D, a non-finite ``x``, or ``columns`` < 1.
    """
    from PIL import Image, ImageDraw, ImageFont

    if not panels:
        raise ValueError("render_line_charts needs at least one panel")
    if columns < 1:
        raise ValueError(f"columns must be >= 1, got {columns}")
    checked = {}
    for name, series in panels.items():
        if not series:
            raise ValueError(f"panel {name!r} has no series")
        checked[name] = {}
        for label, (x, y) in series.items():
            x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
            if x.ndim != 1 or x.shape != y.shape:
                raise ValueError(f"series {label!r} of panel {name!r}: x {x.shape} and y {y.shape} must be "
                                 "1-D of one length")
            if not np.isfinite(x).all():
                raise ValueError(f"series {label!r} of panel {name!r}: x has non-finite values")
            checked[name][label] = (x, y)
    fonts = ImageFont.load_default(size=13), ImageFont.load_default(size=11)
    top = 30 if title else 6
    rows = -(-len(checked) // columns)
    img = Image.new("RGB", (columns * panel_width, top + rows * panel_height), "white")
    draw = ImageDraw.Draw(img)
    if title:
        draw.text((10, 8), title, fill="black", font=fonts[0])
    left, right, head, foot = CHART_MARGINS
    for i, (name, series) in enumerate(checked.items()):
        px, py = (i % columns) * panel_width, top + (i // columns) * panel_height
        _draw_chart_panel(draw, (px + left, py + head, px + panel_width - right, py + panel_height - foot),
                          name, series, fonts)
    return np.asarray(img)
