"""Contact encoding via depth-weighted Gaussian splats (paper Sec. 3.1).

Every simulation step's contacts become one RGB image aligned with a camera: red is the clipped,
normalised force magnitude, green/blue the projected force direction, and each contact is a
Gaussian disc whose radius grows with the force. Overlaps are blended by a per-pixel weighted
average in which nearer contacts weigh more (a soft z-buffer).

Conventions (shared by the whole project and its tests):

* ``x = R_cw (p - c)``; ``X`` is depth along the camera's forward axis, ``Y`` points left and
  ``Z`` up. Contacts with ``X < x_min`` are dropped.
* ``u = cx - fx * Y / X`` is the column and ``v = cy - fy * Z / X`` the row; images are indexed
  ``[v, u]`` and pixel centres sit on integers. The splat centre is the nearest pixel centre,
  rounded half-up: ``floor(u + 0.5)``.
* Force direction: the endpoint ``p + s f`` with ``s = L / |f|`` and
  ``L = seg_len_min + (seg_len_max - seg_len_min) * min(|f|, m_max) / m_max`` metres; an endpoint
  behind the near plane is first pulled back along the segment to ``X = x_min``. The projected
  displacement ``(du, dv)`` is normalised; ``G = (du_hat + 1) / 2``, ``B = (dv_hat + 1) / 2``; a
  zero displacement or zero force gives ``G = B = 0.5``. ``R = min(|f|, m_max) / m_max``.
* Radius ``r = r_min + (r_max - r_min) * (min(|f|, m_max) / m_max) ** gamma`` pixels; kernel
  ``exp(-(du^2 + dv^2) / (2 sigma^2))`` with ``sigma = r / 3`` over the integer offsets with
  ``du^2 + dv^2 <= r^2``; depth weight ``exp(-X / tau_depth)``; the image is
  ``sum_i w_i c_i / sum_i w_i`` where ``sum_i w_i > 0`` and 0 elsewhere.

Dimension keys used in names and docstrings: N = contacts (padded, masked by ``valid``),
H, W = image rows and columns, K = side of the square window around each splat centre.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from chronodreamer_jax import on_cuda_gpu

__all__ = [
    "Camera",
    "SplatConfig",
    "render_contact_splat",
    "check_contacts",
    "fit_m_max",
    "camera_from_mujoco",
    "splat_to_uint8",
]

# Projected force displacements shorter than this (pixels) count as zero: a force along the
# viewing ray has no image-plane direction, and float32 round-off would otherwise give it a
# random one.
_MIN_DIRECTION_PIXELS = 1e-6


class Camera(NamedTuple):
    """A pinhole camera, as a pytree; every leaf may carry the same leading batch axes ``(...)``.

    Attributes:
      position: ``(..., 3)`` camera centre ``c`` in the world frame (metres).
      R_cw: ``(..., 3, 3)`` rotation from world to camera: rows are the camera's forward (depth
        ``X``), left (``Y``) and up (``Z``) axes expressed in the world frame.
      fx, fy: ``(...)`` focal lengths in pixels.
      cx, cy: ``(...)`` principal point in pixels (pixel centres on integers, so the centre of a
        ``W``-wide image is ``(W - 1) / 2``).
    """

    position: jax.Array
    R_cw: jax.Array
    fx: jax.Array
    fy: jax.Array
    cx: jax.Array
    cy: jax.Array


@dataclasses.dataclass(frozen=True)
class SplatConfig:
    """Static settings of the splat renderer (hashable: it is a static argument of the jit).

    Attributes:
      height, width: image size in pixels (256 x 256 as in the paper; 64 x 64 in the demo).
      m_max: force magnitude (N) at which red, radius and segment length saturate. The paper
        chooses it from the data's force quantiles: see :func:`fit_m_max`. 20 N is the 95th
        percentile order of the arm-object contact forces of our tabletop scenes.
      r_min, r_max: splat radius bounds in pixels, ``0 < r_min <= r_max``; the defaults suit a
        256-pixel image (scale them with the image for other sizes).
      gamma: shaping exponent of the radius, ``>= 1`` (paper); 1.5 keeps light contacts small.
      tau_depth: depth scale (m) of the weight ``exp(-X / tau_depth)``; 0.5 m makes a contact
        10 cm nearer weigh about 22% more, enough to win overlaps without erasing the far one.
      x_min: near plane (m); contacts nearer than this are dropped.
      seg_len_min, seg_len_max: length (m) of the force segment whose projection gives the
        direction, affine in the clipped magnitude. Only its direction is stored, but its
        length decides how perspective bends the projected direction.
    """

    height: int = 256
    width: int = 256
    m_max: float = 20.0
    r_min: float = 2.0
    r_max: float = 8.0
    gamma: float = 1.5
    tau_depth: float = 0.5
    x_min: float = 0.02
    seg_len_min: float = 0.01
    seg_len_max: float = 0.05

    def __post_init__(self):
        problems = []
        if self.height <= 0 or self.width <= 0:
            problems.append(f"image size must be positive, got {self.height}x{self.width}")
        if not self.m_max > 0:
            problems.append(f"m_max must be > 0, got {self.m_max}")
        if not 0 < self.r_min <= self.r_max:
            problems.append(f"need 0 < r_min <= r_max, got r_min={self.r_min}, r_max={self.r_max}")
        if not self.gamma >= 1:
            problems.append(f"gamma must be >= 1, got {self.gamma}")
        if not self.tau_depth > 0:
            problems.append(f"tau_depth must be > 0, got {self.tau_depth}")
        if not self.x_min > 0:
            problems.append(f"x_min must be > 0, got {self.x_min}")
        if not 0 <= self.seg_len_min <= self.seg_len_max:
            problems.append(
                f"need 0 <= seg_len_min <= seg_len_max, got {self.seg_len_min}, {self.seg_len_max}"
            )
        if problems:
            raise ValueError("invalid SplatConfig: " + "; ".join(problems))

    @property
    def window_radius(self) -> int:
        """Half-side of the square of integer offsets that can lie inside any splat's disc."""
        return int(math.floor(self.r_max))


def check_contacts(points, forces, valid) -> None:
    """Validates contacts outside jit: shapes ``(..., N, 3)``, ``(..., N, 3)``, ``(..., N)``.

    Raises:
      ValueError: naming the problem: a wrong rank or shape, mismatched leading axes, a non-bool
        ``valid``, or NaN/inf in the position or force of a valid contact.
    """
    points = np.asarray(points)
    forces = np.asarray(forces)
    valid = np.asarray(valid)
    if points.ndim < 2 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., N, 3), got {points.shape}")
    if forces.shape != points.shape:
        raise ValueError(f"forces must have the shape of points {points.shape}, got {forces.shape}")
    if valid.shape != points.shape[:-1]:
        raise ValueError(f"valid must have shape {points.shape[:-1]}, got {valid.shape}")
    if valid.dtype != np.bool_:
        raise ValueError(f"valid must be a bool mask, got dtype {valid.dtype}")
    for name, arr in (("points", points), ("forces", forces)):
        bad = valid & ~np.all(np.isfinite(arr), axis=-1)
        if bad.any():
            where = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(
                f"{int(bad.sum())} valid contact(s) have non-finite {name} (first at index {where}: "
                f"{arr[where].tolist()})"
            )


def fit_m_max(forces, valid, q: float = 0.95) -> float:
    """The paper's quantile-based force scale: the ``q``-quantile of valid force magnitudes.

    Args:
      forces: ``(..., N, 3)`` contact forces of a dataset (any leading axes).
      valid: ``(..., N)`` bool mask.
      q: quantile in ``(0, 1]``.

    Returns:
      The quantile as a Python float, for ``SplatConfig(m_max=...)``.

    Raises:
      ValueError: ``q`` outside ``(0, 1]``, mismatched shapes, non-finite valid forces, no valid
        contact, or a quantile of zero (all valid forces are zero).
    """
    if not 0 < q <= 1:
        raise ValueError(f"q must be in (0, 1], got {q}")
    forces = np.asarray(forces, dtype=np.float64)
    valid = np.asarray(valid)
    if forces.shape[-1:] != (3,) or valid.shape != forces.shape[:-1]:
        raise ValueError(f"need forces (..., N, 3) and valid (..., N); got {forces.shape}, {valid.shape}")
    magnitudes = np.linalg.norm(forces[valid.astype(bool)], axis=-1)
    if magnitudes.size == 0:
        raise ValueError("fit_m_max: no valid contact to fit the force scale on")
    if not np.all(np.isfinite(magnitudes)):
        raise ValueError("fit_m_max: non-finite valid contact forces")
    m_max = float(np.quantile(magnitudes, q))
    if m_max <= 0:
        raise ValueError(f"fit_m_max: the {q}-quantile of the force magnitudes is {m_max}; need > 0")
    return m_max


def camera_from_mujoco(cam_xpos, cam_xmat, fovy_deg, height: int, width: int) -> Camera:
    """A :class:`Camera` from a MuJoCo camera's world pose (``data.cam_xpos``, ``data.cam_xmat``).

    MuJoCo cameras look along their local ``-z`` with ``x`` right and ``y`` up; the columns of
    ``cam_xmat`` are those axes in the world frame. Here the rows of ``R_cw`` are forward
    (``-z``), left (``-x``) and up (``y``). The focal length follows MuJoCo's vertical field of
    view with square pixels, and the principal point is the image centre in pixel-centre
    coordinates, so that splats line up with ``mujoco.Renderer`` images.

    Args:
      cam_xpos: ``(..., 3)``; cam_xmat: ``(..., 3, 3)`` or ``(..., 9)``; fovy_deg: scalar or ``(...)``.
    """
    cam_xpos = jnp.asarray(cam_xpos, jnp.float32)
    cam_xmat = jnp.asarray(cam_xmat, jnp.float32)
    if cam_xmat.shape[-1] == 9:
        cam_xmat = cam_xmat.reshape(cam_xmat.shape[:-1] + (3, 3))
    x_axis, y_axis, z_axis = cam_xmat[..., :, 0], cam_xmat[..., :, 1], cam_xmat[..., :, 2]
    r_cw = jnp.stack([-z_axis, -x_axis, y_axis], axis=-2)
    batch = cam_xpos.shape[:-1]
    f = (height / 2.0) / jnp.tan(jnp.deg2rad(jnp.asarray(fovy_deg, jnp.float32)) / 2.0)
    f = jnp.broadcast_to(f, batch)
    return Camera(
        position=cam_xpos,
        R_cw=r_cw,
        fx=f,
        fy=f,
        cx=jnp.full(batch, (width - 1) / 2.0, jnp.float32),
        cy=jnp.full(batch, (height - 1) / 2.0, jnp.float32),
    )


def splat_to_uint8(image) -> jax.Array:
    """Stores a splat image in ``[0, 1]`` as uint8: ``round(255 * clip(I, 0, 1))``."""
    return jnp.round(jnp.clip(image, 0.0, 1.0) * 255.0).astype(jnp.uint8)


def _rotate(r_cw, x):
    """``R x`` for ``(B, 1, 3, 3)`` rotations and ``(B, N, 3)`` vectors, as multiply-adds.

    An einsum here becomes one library matmul call per product on the CPU (two tiny calls that
    cost more than the arithmetic); the broadcast form fuses with its neighbours instead.
    """
    return jnp.sum(r_cw * x[..., None, :], axis=-1)


def _contact_attributes(points_BN3, forces_BN3, valid_BN, camera: Camera, cfg: SplatConfig):
    """Per-contact centre, radius, colour and depth weight; all ``(B, N[, 3])`` float32.

    The depth weight is exactly 0 for a contact that is masked, non-finite or before the near
    plane, and only for such a contact or one so far away that ``exp(-X / tau_depth)``
    underflows (which adds nothing to any sum either).
    """
    finite = jnp.all(jnp.isfinite(points_BN3), -1) & jnp.all(jnp.isfinite(forces_BN3), -1)
    active = valid_BN & finite
    # Zero the masked contacts so that NaN/inf never reaches the arithmetic (0 * NaN is NaN).
    p = jnp.where(active[..., None], points_BN3, 0.0)
    f = jnp.where(active[..., None], forces_BN3, 0.0)
    r_cw = camera.R_cw[:, None]  # (B, 1, 3, 3)
    x = _rotate(r_cw, p - camera.position[:, None, :])
    depth, left, up = x[..., 0], x[..., 1], x[..., 2]
    active = active & (depth >= cfg.x_min)
    depth = jnp.where(active, depth, 1.0)
    fx, fy = camera.fx[:, None], camera.fy[:, None]
    cx, cy = camera.cx[:, None], camera.cy[:, None]
    u = cx - fx * left / depth
    v = cy - fy * up / depth

    magnitude = jnp.linalg.norm(f, axis=-1)
    scaled = jnp.minimum(magnitude, cfg.m_max) / cfg.m_max
    seg_len = cfg.seg_len_min + (cfg.seg_len_max - cfg.seg_len_min) * scaled
    safe_magnitude = jnp.where(magnitude > 0, magnitude, 1.0)
    step = jnp.where(magnitude > 0, seg_len / safe_magnitude, 0.0)
    disp = _rotate(r_cw, step[..., None] * f)  # camera-frame segment
    end_depth = depth + disp[..., 0]
    # Pull an endpoint behind the near plane back along the segment onto X = x_min.
    behind = end_depth < cfg.x_min
    shrink = jnp.where(behind, (depth - cfg.x_min) / jnp.where(behind, depth - end_depth, 1.0), 1.0)
    disp = disp * shrink[..., None]
    end_depth = depth + disp[..., 0]
    # u_end - u written without the cancellation of two nearly equal projections.
    denom = depth * jnp.maximum(end_depth, cfg.x_min)
    du = -fx * (disp[..., 1] * depth - left * disp[..., 0]) / denom
    dv = -fy * (disp[..., 2] * depth - up * disp[..., 0]) / denom
    length = jnp.sqrt(du * du + dv * dv)
    has_direction = length > _MIN_DIRECTION_PIXELS
    safe_length = jnp.where(has_direction, length, 1.0)
    green = jnp.where(has_direction, (du / safe_length + 1.0) * 0.5, 0.5)
    blue = jnp.where(has_direction, (dv / safe_length + 1.0) * 0.5, 0.5)
    colour = jnp.stack([scaled, green, blue], axis=-1)

    radius = cfg.r_min + (cfg.r_max - cfg.r_min) * scaled**cfg.gamma
    depth_weight = jnp.where(active, jnp.exp(-depth / cfg.tau_depth), 0.0)
    # Centres far outside the image only need to stay far outside: clip before the int cast.
    margin = 2.0 * cfg.window_radius + 2.0
    u = jnp.clip(jnp.floor(u + 0.5), -margin, cfg.width + margin)
    v = jnp.clip(jnp.floor(v + 0.5), -margin, cfg.height + margin)
    return u.astype(jnp.int32), v.astype(jnp.int32), radius, colour, depth_weight


def _accumulator_size(cfg: SplatConfig):
    """``(rows, cols)`` of the accumulators: the image, grown to one window where it is smaller."""
    size = 2 * cfg.window_radius + 1
    return max(cfg.height, size), max(cfg.width, size)


def _windows(u, v, radius, depth_weight, cfg: SplatConfig):
    """Each contact's window start and its ``K x K`` splat weights (any leading axes).

    The window of the centre ``(v, u)`` is ``[v - k, v + k] x [u - k, u + k]`` (``k`` =
    :attr:`SplatConfig.window_radius`, ``K = 2k + 1``) with its start clamped into the
    accumulator, so that no padding is needed: a clamped window still covers every in-image pixel
    of the disc, and the weights are computed from the true centre, so the pixels the shift brings
    in lie outside the disc and weigh exactly 0.

    The Gaussian is evaluated separably, ``exp(-a dv^2) * exp(-a du^2)`` on the ``2K`` offsets
    instead of ``K^2`` exponentials per contact (the same value up to float32 rounding).

    Returns:
      ``row0, col0`` int32 window starts and ``weight`` float32 ``(..., K, K)``.
    """
    k = cfg.window_radius
    size = 2 * k + 1
    rows, cols = _accumulator_size(cfg)
    row0 = jnp.clip(v - k, 0, rows - size)
    col0 = jnp.clip(u - k, 0, cols - size)
    offsets = jnp.arange(size, dtype=jnp.int32)
    # Offsets of the window's rows and columns from the contact's centre: (..., K) each; small
    # integers, so exact in float32.
    dv = ((row0 - v)[..., None] + offsets).astype(jnp.float32)
    du = ((col0 - u)[..., None] + offsets).astype(jnp.float32)
    r2 = (radius * radius)[..., None]
    # exp(-(du^2 + dv^2) / (2 sigma^2)) with sigma = r / 3, inside the disc du^2 + dv^2 <= r^2.
    g_row = jnp.exp(-4.5 * dv * dv / r2) * depth_weight[..., None]
    g_col = jnp.exp(-4.5 * du * du / r2)
    inside = dv[..., :, None] ** 2 + du[..., None, :] ** 2 <= r2[..., None]
    weight = jnp.where(inside, g_row[..., :, None] * g_col[..., None, :], 0.0)
    return row0, col0, weight


def _crop(image_BHW3, cfg: SplatConfig):
    if image_BHW3.shape[1:3] == (cfg.height, cfg.width):
        return image_BHW3
    return image_BHW3[:, : cfg.height, : cfg.width]


def _render_scatter(points_BN3, forces_BN3, valid_BN, camera: Camera, cfg: SplatConfig):
    """Renders ``B`` frames with one windowed scatter-add over the whole batch: ``(B, H, W, 3)``.

    The parallel method (the default off the CPU): each contact's ``K x K`` window of weighted
    colours and weights is added into a ``(B, H, W, 4)`` accumulator by one windowed scatter-add
    (XLA's ``update_window_dims``: ``B*N`` window updates of contiguous rows), then one fused
    pass normalises, ``sum w c / sum w`` where ``sum w > 0`` and 0 elsewhere. ``B*N*K^2`` work
    instead of the ``B*H*W*N`` of a dense per-pixel sum (about 250x fewer at 256x256, N=64).
    Exact: the paper's sums, added in another order (float32 round-off only).
    """
    batch, n = points_BN3.shape[:2]
    size = 2 * cfg.window_radius + 1
    rows, cols = _accumulator_size(cfg)
    u, v, radius, colour, depth_weight = _contact_attributes(points_BN3, forces_BN3, valid_BN, camera, cfg)
    row0, col0, weight = _windows(u, v, radius, depth_weight, cfg)
    updates = jnp.concatenate([weight[..., None] * colour[:, :, None, None, :], weight[..., None]], axis=-1)

    frame = jnp.broadcast_to(jnp.arange(batch, dtype=jnp.int32)[:, None], (batch, n))
    starts = jnp.stack([frame, row0, col0], axis=-1).reshape(batch * n, 3)
    acc = jnp.zeros((batch, rows, cols, 4), jnp.float32)
    dims = jax.lax.ScatterDimensionNumbers(
        update_window_dims=(1, 2, 3), inserted_window_dims=(0,), scatter_dims_to_operand_dims=(0, 1, 2)
    )
    acc = jax.lax.scatter_add(acc, starts, updates.reshape(batch * n, size, size, 4), dims,
                              indices_are_sorted=True, unique_indices=False)
    acc = _crop(acc, cfg)
    # sum w c / sum w, and 0 where no weight fell: there the colour sums are 0 too, so dividing by
    # max(sum w, smallest normal float) gives it without a mask. One elementwise pass over the
    # accumulator (the masked form cost a separate 0.4 ms compare pass per 1024 frames on an H100).
    return acc[..., :3] / jnp.maximum(acc[..., 3:], jnp.finfo(jnp.float32).tiny)


def _render_loops(points_BN3, forces_BN3, valid_BN, camera: Camera, cfg: SplatConfig):
    """Renders ``B`` frames with loops of in-place window updates: ``(B, H, W, 3)``.

    The CPU method. XLA's CPU backend has no native scatter (a scatter becomes a loop of window
    updates anyway), and its passes over a whole image with 3 or 4 channels innermost are slow,
    so the cost of the scatter method at N <= 64 was its zero-fill of the 4-channel accumulator
    and its normalisation pass, not the ``K x K`` windows. Here the image is normalised where it
    is written instead of in a pass of its own. For each frame:

    1. ``S = sum_i w_i`` into an ``(H, W)`` weight plane, one ``K x K`` window per contact;
    2. ``I += (w_i / S) c_i`` into the frame of the zero-filled ``(B, H, W, 3)`` output, window
       by window, reading ``S`` back over the same window (``w_i > 0`` implies ``S >= w_i > 0``;
       where ``S = 0`` every ``w_i`` is 0 and the pixel stays 0).

    ``sum_i (w_i / S) c_i`` is ``sum_i w_i c_i / sum_i w_i`` up to float32 rounding. The only
    full-image passes left are the zero-fills of the one-channel weight plane (cache-resident,
    reused by every frame) and of the output, which must be written once anyway. Frames go
    through an outer loop that writes straight into the batch's output, so a large batch costs
    no extra copy per frame. Masked contacts go through the loops with all-zero windows.
    """
    batch, n = points_BN3.shape[:2]
    size = 2 * cfg.window_radius + 1
    rows, cols = _accumulator_size(cfg)
    u, v, radius, colour, depth_weight = _contact_attributes(points_BN3, forces_BN3, valid_BN, camera, cfg)
    row0, col0, weight = _windows(u, v, radius, depth_weight, cfg)  # (B, N), (B, N), (B, N, K, K)
    zero = jnp.zeros((), jnp.int32)

    def render_frame(b, image):
        def add_weight(i, total):
            start = (row0[b, i], col0[b, i])
            window = jax.lax.dynamic_slice(total, start, (size, size))
            return jax.lax.dynamic_update_slice(total, window + weight[b, i], start)

        total = jax.lax.fori_loop(0, n, add_weight, jnp.zeros((rows, cols), jnp.float32))

        def add_colour(i, image):
            start = (row0[b, i], col0[b, i])
            window_total = jax.lax.dynamic_slice(total, start, (size, size))
            share = jnp.where(window_total > 0, weight[b, i] / jnp.where(window_total > 0, window_total, 1.0), 0.0)
            start = (b,) + start + (zero,)
            window = jax.lax.dynamic_slice(image, start, (1, size, size, 3))
            return jax.lax.dynamic_update_slice(image, window + (share[..., None] * colour[b, i])[None], start)

        return jax.lax.fori_loop(0, n, add_colour, image)

    image = jax.lax.fori_loop(0, batch, render_frame, jnp.zeros((batch, rows, cols, 3), jnp.float32))
    return _crop(image, cfg)


# Side of the square pixel tiles of the tiles method, and how many contacts one tile takes before
# that method falls back to the scatter method. A disc reaches floor(r_max) pixels (8 at the
# default 256x256 settings), so a contact touches at most 2 x 2 tiles of 16. N contacts spread
# over a 256x256 image put ~N / 64 into a tile's reach: bench_splat's random scenes at N = 256,
# batch 1024, average 2.8 per tile and at most 14 in any of the 262,144 tiles. Contacts clustered
# on one object can exceed the capacity: those calls take the exact scatter path instead.
_TILE = 16
_TILE_CAPACITY = 16


def _render_tiles(points_BN3, forces_BN3, valid_BN, camera: Camera, cfg: SplatConfig, capacity: int | None = None):
    """Renders ``B`` frames by a gather per pixel tile: ``(B, H, W, 3)``, without atomics.

    The scatter method's cost on a GPU is its ``(B, H, W, 4)`` accumulator: a zero-fill, ``B*N*K^2*4``
    atomic adds, and a normalisation pass that reads it back. Here every ``16 x 16`` tile of a
    frame gathers the contacts whose disc can reach it (at most ``capacity``, in contact order),
    and each output pixel is the paper's ``sum w c / sum w`` over those, computed in one fused
    reduction with no accumulator in memory:

    1. per tile (``T`` of them), the set of contacts whose ``floor(r)``-reach square overlaps it,
       packed into bits, and the indices of the first ``capacity`` of them;
    2. per pixel, ``w_i = exp(-4.5 dv^2 / r^2) * depth weight * exp(-4.5 du^2 / r^2)`` inside the
       disc (as in :func:`_windows`), summed with and without the colour over the tile's slots in
       one elementwise pass laid out in the image's own order (each pixel written once).

    Exact (the same terms as the other methods, summed in another order). The slots per tile are
    the smallest of 2, 4, 8 and ``capacity`` that hold the call's fullest tile (``lax.switch``; the
    work is linear in them). If any tile of the batch has more than ``capacity`` contacts in reach,
    the whole call takes the scatter method, so the result is exact for any input; ``capacity``
    defaults to ``min(N, 16)`` (no overflow is possible for ``N <= 16``).
    """
    batch, n = points_BN3.shape[:2]
    capacity = min(n, _TILE_CAPACITY) if capacity is None else min(n, capacity)
    tiles_y, tiles_x = -(-cfg.height // _TILE), -(-cfg.width // _TILE)
    u, v, radius, colour, depth_weight = _contact_attributes(points_BN3, forces_BN3, valid_BN, camera, cfg)
    # The integer offsets inside a disc of radius r are within floor(r) of its centre on each axis.
    reach = jnp.floor(radius).astype(jnp.int32)
    ty = jnp.arange(tiles_y, dtype=jnp.int32)
    tx = jnp.arange(tiles_x, dtype=jnp.int32)
    near_y = ((v - reach)[..., None] < (ty + 1) * _TILE) & ((v + reach)[..., None] >= ty * _TILE)  # (B, N, TY)
    near_x = ((u - reach)[..., None] < (tx + 1) * _TILE) & ((u + reach)[..., None] >= tx * _TILE)  # (B, N, TX)
    # Which contacts reach each tile, as bit sets: (B, T, words) uint32, bit i of word k for
    # contact 32 k + i. Packing is one reduction whose (B, T, N) mask is never written out, and
    # picking the first C contacts from bits is C rounds of elementwise work on (B, T, words)
    # (a cumulative count over N would be log2(N) passes over a (B, T, N) array).
    words = -(-n // 32)
    pad = words * 32 - n
    active = depth_weight > 0
    if pad:
        near_y, near_x = (jnp.pad(x, ((0, 0), (0, pad), (0, 0))) for x in (near_y, near_x))
        active = jnp.pad(active, ((0, 0), (0, pad)))
    near = (near_y.transpose(0, 2, 1)[:, :, None, :] & near_x.transpose(0, 2, 1)[:, None, :, :]
            & active[:, None, None, :])  # (B, TY, TX, 32 * words)
    bit = jnp.left_shift(jnp.uint32(1), jnp.arange(32, dtype=jnp.uint32))
    bits = jnp.sum(jnp.where(near.reshape(batch, tiles_y * tiles_x, words, 32), bit, jnp.uint32(0)), axis=-1,
                   dtype=jnp.uint32)  # distinct powers of two: the sum is the bitwise or
    count = jnp.sum(jax.lax.population_count(bits), axis=-1).astype(jnp.int32)  # (B, T)

    def render(capacity, _):
        # Slot j: the lowest set bit left after clearing the j lower ones (the j-th contact in reach).
        remaining, slots, used = bits, [], []
        word_ids = jnp.arange(words, dtype=jnp.int32)
        for _ in range(capacity):
            nonzero = remaining != 0
            first = jnp.argmax(nonzero, axis=-1).astype(jnp.int32)  # (B, T): lowest word with a bit
            word = jnp.take_along_axis(remaining, first[..., None], axis=-1)[..., 0]
            lowest = word & (~word + jnp.uint32(1))  # the lowest set bit alone (0 if none)
            slots.append(32 * first + jax.lax.population_count(lowest - jnp.uint32(1)).astype(jnp.int32))
            used.append(jnp.any(nonzero, axis=-1))
            remaining = jnp.where(word_ids == first[..., None], remaining ^ lowest[..., None], remaining)
        slot = jnp.minimum(jnp.stack(slots, -1), n - 1).reshape(batch, tiles_y * tiles_x * capacity)
        used = jnp.stack(used, -1)

        # Each slot's attributes, gathered once: (B, TY, 1, TX, 1, C). Everything below is laid out
        # (B, TY, 16 rows, TX, 16 columns): the image's own row-major order, so the result is a
        # reshape of it, not a transpose.
        def take(x):
            x = jnp.take_along_axis(x, slot, axis=1).reshape(batch, tiles_y, tiles_x, capacity)
            return x[:, :, None, :, None, :]

        cv, cu = take(v).astype(jnp.float32), take(u).astype(jnp.float32)
        r2 = take(radius) ** 2
        w = jnp.where(used.reshape(batch, tiles_y, 1, tiles_x, 1, capacity), take(depth_weight), 0.0)
        paint = [take(colour[..., k]) for k in range(3)]
        offsets = jnp.arange(_TILE, dtype=jnp.float32)
        rows = ((ty * _TILE).astype(jnp.float32)[:, None] + offsets)[None, :, :, None, None]  # (1, TY, 16, 1, 1)
        cols = ((tx * _TILE).astype(jnp.float32)[:, None] + offsets)[None, None, None, :, :]  # (1, 1, 1, TX, 16)
        sums = [0.0] * 4  # w R, w G, w B, w: (B, TY, 16, TX, 16) each
        # The slots unrolled: one elementwise chain XLA fuses into a single pass that writes each
        # pixel once (a reduction over a slot axis would write (B, H, W, 4) partial sums first).
        for j in range(capacity):
            dv2 = (rows - cv[..., j]) ** 2
            du2 = (cols - cu[..., j]) ** 2
            r2_j = r2[..., j]
            # exp(-a dv^2) * exp(-a du^2), as in _windows, inside the disc du^2 + dv^2 <= r^2.
            weight = jnp.where(dv2 + du2 <= r2_j, jnp.exp(-4.5 * dv2 / r2_j) * w[..., j] * jnp.exp(-4.5 * du2 / r2_j), 0.0)
            for k in range(3):
                sums[k] = sums[k] + weight * paint[k][..., j]
            sums[3] = sums[3] + weight
        total = jnp.maximum(sums[3], jnp.finfo(jnp.float32).tiny)
        image = jnp.stack([sums[k] / total for k in range(3)], axis=-1)  # (B, TY, 16, TX, 16, 3)
        image = image.reshape(batch, tiles_y * _TILE, tiles_x * _TILE, 3)
        return image[:, : cfg.height, : cfg.width]

    def fall_back(_):
        return _render_scatter(points_BN3, forces_BN3, valid_BN, camera, cfg)

    # The work is linear in the slots per tile, so the call takes the smallest of a few static
    # capacities that holds its fullest tile (e.g. 8 for bench_splat's N = 64 scenes, 16 for N = 256).
    capacities = sorted({c for c in (2, 4, 8) if c < capacity} | {capacity})
    branch = sum((jnp.max(count) > c).astype(jnp.int32) for c in capacities)
    return jax.lax.switch(branch, [functools.partial(render, c) for c in capacities] + [fall_back], None)


# Pixel block of one program of the pallas method: rows x flat columns of the (H, 3 W) view of the
# image (its three channels interleaved, as the output lies in memory). Triton blocks must be powers
# of two, and 3 W is a multiple of 128 only where W is, so the flat view (not whole pixels) is
# blocked. Each program walks its band's contacts one at a time, a chain of dependent scalar loads
# and branches: latency, not arithmetic, bounds it, so small programs of one warp (many resident per
# SM to hide it) were fastest. Measured on an H200 at batch 1024, N = 256 (thirtieth session,
# docs/benchmarks.md): 8 x 128 with 1 warp 1.37 ms, 2 warps 1.54, 4 warps 2.06; 32 x 128 with 4
# warps 3.06; 4 x 128 and 8 x 64 with 1 warp 1.41 and 1.44.
_PALLAS_BLOCK = (8, 128)
_PALLAS_WARPS = 1


def _largest_power_of_two_dividing(n: int, cap: int) -> int:
    """The largest power of two that divides ``n`` and is at most ``cap`` (1 for odd ``n``)."""
    block = 1
    while block * 2 <= cap and n % (block * 2) == 0:
        block *= 2
    return block


def _row_band_ranges(v_BN, depth_weight_BN, height: int, block_rows: int, reach: float):
    """The contacts' order by row and, per band of ``block_rows`` output rows, the range of that
    order whose centres lie within ``reach`` rows of the band.

    Returns ``order`` ``(B, N)`` int32 (a stable argsort of the centre rows, contacts with zero
    depth weight last) and ``ranges`` ``(B, H / block_rows, 2)`` int32 ``[start, end)``: a contact
    outside a band's range has its centre more than ``reach`` rows above or below the band, so no
    disc of radius ``<= reach`` reaches it. The sorted rows make each range contiguous; counting
    (not a search) finds its ends, ``B x bands x N`` comparisons.
    """
    key = jnp.where(depth_weight_BN > 0, v_BN.astype(jnp.float32), jnp.inf)
    order = jnp.argsort(key, axis=-1, stable=True).astype(jnp.int32)
    key = jnp.take_along_axis(key, order, axis=-1)
    row_lo = jnp.arange(0, height, block_rows, dtype=jnp.float32)  # (bands,)
    row_hi = row_lo + (block_rows - 1)
    start = jnp.sum(key[:, None, :] < (row_lo - reach)[None, :, None], axis=-1)
    end = jnp.sum(key[:, None, :] <= (row_hi + reach)[None, :, None], axis=-1)
    return order, jnp.stack([start, end], axis=-1).astype(jnp.int32)


def _render_pallas(points_BN3, forces_BN3, valid_BN, camera: Camera, cfg: SplatConfig, block=None,
                   warps: int = _PALLAS_WARPS, interpret: bool | None = None, row_bands: bool = True):
    """Renders ``B`` frames with a Pallas kernel that writes each pixel once: ``(B, H, W, 3)``.

    One program per ``(frame, rows, flat columns)`` block of the output viewed as ``(B, H, 3 W)``
    (channels interleaved, so the result is a free reshape). It walks the frame's contacts, skips
    (a scalar branch) those whose disc of radius ``r`` cannot reach its block, and adds the others'
    weights ``w = exp(-4.5 dv^2 / r^2) * depth weight * exp(-4.5 du^2 / r^2)`` inside the disc (as
    in :func:`_windows`) and colour-weighted weights into two accumulators held in registers; then
    it writes ``sum w c / max(sum w, tiny)`` once. No accumulator in memory, no zero-fill, no
    atomics, no normalisation pass: the memory traffic is the output's write and the contacts'
    small attribute table. Each flat element computes its own pixel's weight, so a pixel's weight
    is evaluated three times (once per channel).

    Which contacts a program walks: with ``row_bands`` (the default) only those whose centres lie
    within ``r_max`` rows of its band of rows. The contacts are sorted by row and each band gets
    one contiguous range (:func:`_row_band_ranges`). Without, all ``N`` (on an H200 at N = 256,
    batch 1024, and 32 x 128 blocks of 4 warps: 7.3 ms unbanded, 3.1 ms banded; the default block
    1.4 ms, docs/benchmarks.md).

    Exact: the paper's sums, added in row order (contact order with ``row_bands=False``; float32
    round-off only). On a CPU the kernel runs in Pallas' interpreter (slow; for tests). ``block``
    is ``(rows, flat columns)``, powers of two dividing ``H`` and ``3 W`` (default: the largest
    such up to :data:`_PALLAS_BLOCK`); ``warps`` the Triton warps per program; ``interpret``
    defaults to whether the backend is the CPU.
    """
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as pl_triton

    batch, n = points_BN3.shape[:2]
    height, width = cfg.height, cfg.width
    if n == 0:  # no contacts: a zero-sized attribute table is no block Triton can load
        return jnp.zeros((batch, height, width, 3), jnp.float32)
    flat = 3 * width
    if block is None:
        block = (_largest_power_of_two_dividing(height, _PALLAS_BLOCK[0]),
                 _largest_power_of_two_dividing(flat, _PALLAS_BLOCK[1]))
    block_rows, block_cols = block
    if height % block_rows or flat % block_cols:
        raise ValueError(f"pallas block {block} must divide the (H, 3 W) = ({height}, {flat}) image view")
    u, v, radius, colour, depth_weight = _contact_attributes(points_BN3, forces_BN3, valid_BN, camera, cfg)
    # (B, 8, N): the scalars each program reads per contact, one row per attribute.
    table = jnp.stack([u.astype(jnp.float32), v.astype(jnp.float32), radius, radius * radius, depth_weight,
                       colour[..., 0], colour[..., 1], colour[..., 2]], axis=1)
    bands = height // block_rows
    if row_bands:
        # A radius is r_max at most, up to float32 round-off in its affine formula; centres and
        # rows are integers, so this reach keeps every row a disc can touch.
        order, ranges = _row_band_ranges(v, depth_weight, height, block_rows, float(cfg.r_max) * (1 + 1e-5))
        table = jnp.take_along_axis(table, order[:, None, :], axis=-1)
    else:
        ranges = jnp.broadcast_to(jnp.array([0, n], jnp.int32), (batch, bands, 2))
    flat_index = np.arange(flat)
    pixel_col = jnp.asarray(flat_index // 3, jnp.float32)  # (3 W,) pixel column of each flat column
    channel = jnp.asarray(flat_index % 3, jnp.int32)  # (3 W,) its channel

    def kernel(table_ref, ranges_ref, pixel_col_ref, channel_ref, out_ref):
        row_lo = (pl.program_id(1) * block_rows).astype(jnp.float32)
        col_start = pl.program_id(2) * block_cols
        col_lo = (col_start // 3).astype(jnp.float32)
        col_hi = ((col_start + block_cols - 1) // 3).astype(jnp.float32)
        row_hi = row_lo + (block_rows - 1)
        rows = row_lo + jnp.arange(block_rows, dtype=jnp.int32).astype(jnp.float32)  # (R,)
        cols = pixel_col_ref[...]  # (C,)
        chan = channel_ref[...]

        def add_contact(i, sums):
            cu, cv, r, dw = table_ref[0, i], table_ref[1, i], table_ref[2, i], table_ref[4, i]
            reaches = ((dw > 0) & (cv + r >= row_lo) & (cv - r <= row_hi)
                       & (cu + r >= col_lo) & (cu - r <= col_hi))

            def add(sums):
                painted, total = sums
                r2 = table_ref[3, i]
                paint = jnp.where(chan == 0, table_ref[5, i], jnp.where(chan == 1, table_ref[6, i], table_ref[7, i]))
                dv = rows - cv
                du = cols - cu
                g_row = jnp.exp(-4.5 * dv * dv / r2) * dw
                g_col = jnp.exp(-4.5 * du * du / r2)
                inside = (dv * dv)[:, None] + (du * du)[None, :] <= r2
                weight = jnp.where(inside, g_row[:, None] * g_col[None, :], 0.0)
                return painted + weight * paint[None, :], total + weight

            return jax.lax.cond(reaches, add, lambda sums: sums, sums)

        zeros = jnp.zeros((block_rows, block_cols), jnp.float32)
        painted, total = jax.lax.fori_loop(ranges_ref[0], ranges_ref[1], add_contact, (zeros, zeros))
        out_ref[...] = painted / jnp.maximum(total, jnp.finfo(jnp.float32).tiny)

    grid = (batch, bands, flat // block_cols)
    image = pl.pallas_call(
        kernel,
        out_shape=jax.ShapeDtypeStruct((batch, height, flat), jnp.float32),
        grid=grid,
        in_specs=[pl.BlockSpec((None, 8, n), lambda b, i, j: (b, 0, 0)),
                  pl.BlockSpec((None, None, 2), lambda b, i, j: (b, i, 0)),
                  pl.BlockSpec((block_cols,), lambda b, i, j: (j,)),
                  pl.BlockSpec((block_cols,), lambda b, i, j: (j,))],
        out_specs=pl.BlockSpec((None, block_rows, block_cols), lambda b, i, j: (b, i, j)),
        interpret=jax.default_backend() == "cpu" if interpret is None else interpret,
        # The Triton backend (newer jax picks Mosaic GPU for a call without compiler parameters).
        compiler_params=pl_triton.CompilerParams(num_warps=warps),
        name="render_contact_splat",
    )(table, ranges, pixel_col, channel)
    return image.reshape(batch, height, width, 3)


_METHODS = {"scatter": _render_scatter, "loops": _render_loops, "tiles": _render_tiles, "pallas": _render_pallas}


@functools.partial(jax.jit, static_argnames=("cfg", "frames_per_scatter", "method"))
def _render_batch(points_BN3, forces_BN3, valid_BN, camera: Camera, cfg: SplatConfig, frames_per_scatter,
                  method: str = "scatter"):
    """``(B, H, W, 3)``, rendering ``frames_per_scatter`` frames per call of ``method`` (``None``: all ``B``).

    ``method`` is ``"scatter"`` (:func:`_render_scatter`, one scatter over the frames given) or
    ``"loops"`` (:func:`_render_loops`, which walks the frames itself). On a GPU one scatter over
    the whole batch keeps every core busy. Chunks (a ``lax.map`` over groups of frames) bound the
    scatter method's accumulator on a CPU, where a 64-frame accumulator fell out of the caches
    (4x slower per frame than single frames); the loops method needs none (its weight plane is
    one frame's), and a chunked call only adds a copy of each chunk into the stacked result.
    """
    render = _METHODS[method]
    batch = points_BN3.shape[0]
    if frames_per_scatter is None or batch <= frames_per_scatter:
        return render(points_BN3, forces_BN3, valid_BN, camera, cfg)
    chunk = frames_per_scatter
    pad = (-batch) % chunk

    def split(x):
        x = jnp.concatenate([x, jnp.zeros((pad,) + x.shape[1:], x.dtype)]) if pad else x
        return x.reshape((-1, chunk) + x.shape[1:])

    args = jax.tree_util.tree_map(split, (points_BN3, forces_BN3, valid_BN, camera))
    images = jax.lax.map(lambda a: render(*a, cfg), args)
    return images.reshape((-1,) + images.shape[2:])[:batch]


def _default_method():
    """``"loops"`` on a CPU, ``"pallas"`` on an NVIDIA GPU (the kernel is written for Triton's CUDA
    back end), ``"scatter"`` elsewhere."""
    if jax.default_backend() == "cpu":
        return "loops"
    if on_cuda_gpu():
        return "pallas"
    return "scatter"


def render_contact_splat(points, forces, valid, camera: Camera, cfg: SplatConfig = SplatConfig(), *,
                         frames_per_scatter: int | None | str = "auto"):
    """Renders the depth-weighted Gaussian contact splat image of the paper's Sec. 3.1.

    Method, picked by the backend at trace time (both exact: the paper's sums in another order,
    float32 round-off only, checked against a float64 loop reference in the tests):

    * CPU: :func:`_render_loops`, two loops of in-place ``K x K`` window updates per frame, a
      weight plane then the colours already divided by it. XLA's CPU scatter is such a loop
      anyway, and its whole-image passes with 3-4 channels innermost are what cost at small N:
      this leaves only the output's zero-fill and a one-channel plane's (measured 2x faster than
      the scatter method at N = 64, 256x256, batch 1).
    * NVIDIA GPU: :func:`_render_pallas`, a Pallas/Triton kernel with one program per 8 x 128
      block of the output that walks only the contacts near its rows and writes each pixel once
      from registers: no accumulator in memory, no atomics. On an H200 at batch 1024 it took
      1.7x / 2.5x / 4.4x the memory floor at N = 8 / 64 / 256, against 3.8x / 4.4x / 6.4x for the
      scatter method (``bench/bench_splat.py``, docs/benchmarks.md).
    * Other accelerators: :func:`_render_scatter`, one windowed scatter-add over the whole batch
      into a 4-channel accumulator and one fused normalisation pass, which parallelises over all
      frames and contacts. :func:`_render_tiles` (a gather per 16x16 pixel tile, no accumulator
      and no atomics) lost to it on an H100.

    Args:
      points: ``(..., N, 3)`` world contact positions (m).
      forces: ``(..., N, 3)`` world contact forces (N).
      valid: ``(..., N)`` bool; padded or inactive contacts are ``False``. Inside jit, contacts
        with non-finite position or force count as invalid; call :func:`check_contacts` outside
        jit to get an error instead.
      camera: a :class:`Camera` whose leaves have the leading axes ``(...)`` of the contacts
        (or none, to share one camera).
      cfg: a :class:`SplatConfig` (static).
      frames_per_scatter: frames per call of the method (a ``lax.map`` over chunks); ``None``
        and ``"auto"`` render the whole batch in one (on the CPU the loops method walks the
        frames itself, its weight plane one frame's; chunks of 1-4 frames suit the scatter
        method there).

    Returns:
      ``(..., H, W, 3)`` float32 image in ``[0, 1]``: red = clipped force magnitude, green/blue =
      projected force direction, 0 where no contact reaches.

    Jit-compiled (``cfg`` static) and vmappable; any leading axes are flattened into one batch.
    """
    points = jnp.asarray(points, jnp.float32)
    forces = jnp.asarray(forces, jnp.float32)
    valid = jnp.asarray(valid, bool)
    if points.ndim < 2 or points.shape[-1] != 3 or forces.shape != points.shape:
        raise ValueError(f"points and forces must both have shape (..., N, 3); got {points.shape}, {forces.shape}")
    if valid.shape != points.shape[:-1]:
        raise ValueError(f"valid must have shape {points.shape[:-1]}, got {valid.shape}")
    lead = points.shape[:-2]
    n = points.shape[-2]
    camera = Camera(*(jnp.asarray(leaf, jnp.float32) for leaf in camera))
    if camera.position.shape[:-1] != lead:
        if camera.position.shape[:-1] != ():
            raise ValueError(
                f"camera leading axes {camera.position.shape[:-1]} do not match the contacts' {lead}"
            )
        camera = Camera(
            jnp.broadcast_to(camera.position, lead + (3,)),
            jnp.broadcast_to(camera.R_cw, lead + (3, 3)),
            *(jnp.broadcast_to(leaf, lead) for leaf in camera[2:]),
        )
    size = int(np.prod(lead, dtype=np.int64))
    flat_camera = Camera(
        camera.position.reshape(size, 3),
        camera.R_cw.reshape(size, 3, 3),
        *(leaf.reshape(size) for leaf in camera[2:]),
    )
    images = _render_batch(
        points.reshape(size, n, 3), forces.reshape(size, n, 3), valid.reshape(size, n), flat_camera, cfg,
        None if frames_per_scatter == "auto" else frames_per_scatter,
        _default_method(),
    )
    return images.reshape(lead + (cfg.height, cfg.width, 3))
