"""Tests of the contact splat renderer against the NumPy loop reference and its invariants."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from chronodreamer_jax.splat import (
    Camera,
    SplatConfig,
    camera_from_mujoco,
    check_contacts,
    fit_m_max,
    render_contact_splat,
    splat_to_uint8,
)
from chronodreamer_jax import splat as splat_module
from tests.splat_reference import render_contact_splat_reference

# A non-square image catches row/column mix-ups.
CFG = SplatConfig(height=40, width=56, m_max=10.0, r_min=1.5, r_max=5.5, gamma=1.5, tau_depth=0.4,
                  x_min=0.05, seg_len_min=0.01, seg_len_max=0.06)


def _rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _camera(rng, cfg=CFG):
    return Camera(
        position=rng.normal(size=3) * 0.3,
        R_cw=_rotation(rng),
        fx=np.float64(rng.uniform(30, 60)),
        fy=np.float64(rng.uniform(30, 60)),
        cx=np.float64((cfg.width - 1) / 2 + rng.uniform(-3, 3)),
        cy=np.float64((cfg.height - 1) / 2 + rng.uniform(-3, 3)),
    )


def _random_scene(rng, n, cam, cfg=CFG):
    """Contacts in and around the view frustum: overlaps, borders, near-plane and zero-force cases."""
    depth = rng.uniform(-0.2, 1.5, size=n)
    depth[: n // 8] = rng.uniform(cfg.x_min, cfg.x_min + 0.02, size=n // 8)  # near the plane
    lateral = rng.uniform(-0.9, 0.9, size=(n, 2)) * depth[:, None].clip(0.1)
    cam_pts = np.concatenate([depth[:, None], lateral], axis=1)
    points = (cam.R_cw.T @ cam_pts.T).T + cam.position
    scale = rng.choice([0.0, 0.5, 3.0, 8.0, 30.0], size=(n, 1))
    forces = rng.normal(size=(n, 3)) * scale
    # Forces pointing at the camera from near the plane: their endpoint crosses X = x_min.
    toward = n // 8
    forces[toward : 2 * toward] = -(cam.R_cw.T @ np.array([1.0, 0.1, -0.2])) * rng.uniform(2, 20, (toward, 1))
    points[toward : 2 * toward] = cam.position + cam.R_cw.T @ np.array([cfg.x_min + 0.01, 0.0, 0.0])
    points[toward : 2 * toward] += rng.normal(size=(toward, 3)) * 0.003
    valid = rng.uniform(size=n) < 0.85
    return points, forces, valid


def _reference(points, forces, valid, cam, cfg=CFG):
    return render_contact_splat_reference(points, forces, valid, cam.position, cam.R_cw, cam.fx, cam.fy,
                                          cam.cx, cam.cy, cfg)


@pytest.mark.parametrize("seed", range(6))
def test_matches_numpy_reference_on_random_scenes(seed):
    rng = np.random.default_rng(seed)
    cam = _camera(rng)
    points, forces, valid = _random_scene(rng, 48, cam)
    expected = _reference(points, forces, valid, cam)
    got = np.asarray(render_contact_splat(points, forces, valid, cam, CFG))
    assert got.shape == (CFG.height, CFG.width, 3) and got.dtype == np.float32
    assert (expected > 0).any(axis=-1).sum() > 100, "scene should cover a good part of the image"
    np.testing.assert_allclose(got, expected, atol=1e-5, rtol=0)


def _render_with(method, points, forces, valid, cam, cfg=CFG, frames_per_scatter=None):
    """Renders ``(B, N, 3)`` contacts with one camera per frame by the given private method."""
    cam = Camera(*(jnp.asarray(np.asarray(leaf), jnp.float32) for leaf in cam))
    return np.asarray(splat_module._render_batch(
        jnp.asarray(points, jnp.float32), jnp.asarray(forces, jnp.float32), jnp.asarray(valid), cam, cfg,
        frames_per_scatter, method))


def _stack_cameras(cams):
    return Camera(*(np.stack([np.asarray(getattr(c, f), np.float64) for c in cams]) for f in Camera._fields))


@pytest.mark.parametrize("method, frames_per_scatter", [("scatter", None), ("scatter", 2), ("loops", None),
                                                        ("loops", 2), ("tiles", None),
                                                        ("pallas", None)])
def test_both_methods_match_numpy_reference_on_a_batch(method, frames_per_scatter):
    """The CPU (loops) and GPU (scatter, tiles, pallas) methods, whichever backend runs the tests,
    chunked or not (on a CPU the pallas kernel runs in Pallas' interpreter)."""
    rng = np.random.default_rng(11)
    cams = [_camera(rng) for _ in range(3)]
    scenes = [_random_scene(rng, 40, c) for c in cams]
    points, forces, valid = (np.stack([s[i] for s in scenes]) for i in range(3))
    got = _render_with(method, points, forces, valid, _stack_cameras(cams), frames_per_scatter=frames_per_scatter)
    assert got.shape == (3, CFG.height, CFG.width, 3) and got.dtype == np.float32
    for i in range(3):
        expected = _reference(points[i], forces[i], valid[i], cams[i])
        np.testing.assert_allclose(got[i], expected, atol=1e-5, rtol=0)


@pytest.mark.parametrize("method", ["scatter", "loops", "tiles", "pallas"])
@pytest.mark.parametrize("height, width", [(7, 9), (6, 30), (30, 4)])
def test_images_smaller_than_a_window_match_reference(method, height, width):
    """K = 2 floor(r_max) + 1 = 11 here: windows larger than the image on one or both axes."""
    cfg = dataclasses.replace(CFG, height=height, width=width)
    rng = np.random.default_rng(height * 100 + width)
    cam = Camera(np.zeros(3), np.eye(3), 12.0, 11.0, (width - 1) / 2, (height - 1) / 2)
    n = 30
    depth = rng.uniform(0.3, 1.2, n)
    points = np.stack([depth, rng.uniform(-0.5, 0.5, n) * depth, rng.uniform(-0.5, 0.5, n) * depth], 1)
    forces = rng.normal(size=(n, 3)) * rng.uniform(0, 15, (n, 1))
    valid = rng.uniform(size=n) < 0.9
    expected = _reference(points, forces, valid, cam, cfg)
    cams = _stack_cameras([cam])
    got = _render_with(method, points[None], forces[None], valid[None], cams, cfg)[0]
    assert got.shape == (height, width, 3)
    assert (expected > 0).any()
    np.testing.assert_allclose(got, expected, atol=1e-5, rtol=0)


@pytest.mark.parametrize("capacity, keep, slots", [(40, 40, 40), (40, 16, 8), (40, 8, 4), (40, 2, 2), (3, 40, None)])
def test_tiles_method_gathers_or_falls_back_exactly(capacity, keep, slots):
    """The tiles method with room for every contact in reach (capacity >= N: no fallback possible),
    with the first ``keep`` contacts valid (sparser scenes take the 2-, 4- or 8-slot branches), and
    with too little room (3: some tile of these scenes has more in reach, so the call takes the
    scatter path, ``slots`` None); all equal the reference."""
    rng = np.random.default_rng(5)
    cams = [_camera(rng) for _ in range(2)]
    scenes = [_random_scene(rng, 40, c) for c in cams]
    points, forces, valid = (np.stack([s[i] for s in scenes]) for i in range(3))
    valid[:, keep:] = False
    cam = Camera(*(jnp.asarray(np.asarray(leaf), jnp.float32) for leaf in _stack_cameras(cams)))
    args = (jnp.asarray(points, jnp.float32), jnp.asarray(forces, jnp.float32), jnp.asarray(valid), cam)
    # The most contacts within reach of one 16x16 tile, counted in NumPy from the same attributes.
    u, v, radius, _, weight = (np.asarray(a) for a in splat_module._contact_attributes(*args, CFG))
    reach = np.floor(radius).astype(int)
    most = max(
        int(((v - reach < (ty + 1) * 16) & (v + reach >= ty * 16) & (u - reach < (tx + 1) * 16)
             & (u + reach >= tx * 16) & (weight > 0)).sum(axis=1).max())
        for ty in range(-(-CFG.height // 16)) for tx in range(-(-CFG.width // 16)))
    branches = sorted({c for c in (2, 4, 8) if c < capacity} | {capacity})
    taken = next((c for c in branches if most <= c), None)
    assert taken == slots, f"the fullest tile has {most} contacts in reach: the {taken}-slot branch, not {slots}"
    got = np.asarray(jax.jit(lambda *a: splat_module._render_tiles(*a, CFG, capacity=capacity))(*args))
    for i in range(2):
        np.testing.assert_allclose(got[i], _reference(points[i], forces[i], valid[i], cams[i]), atol=1e-5, rtol=0)


def test_dense_overlaps_and_image_borders_match_reference():
    rng = np.random.default_rng(42)
    cam = Camera(np.zeros(3), np.eye(3), 40.0, 35.0, (CFG.width - 1) / 2, (CFG.height - 1) / 2)
    n = 200
    # Many contacts in a small cluster (heavy overlap) plus a ring straddling the image border.
    cluster = np.stack([rng.uniform(0.3, 0.6, n // 2), rng.normal(0, 0.03, n // 2), rng.normal(0, 0.03, n // 2)], 1)
    ang = rng.uniform(0, 2 * np.pi, n // 2)
    border = np.stack([np.full(n // 2, 1.0), 0.72 * np.cos(ang), 0.58 * np.sin(ang)], 1)
    points = np.concatenate([cluster, border])
    forces = rng.normal(size=(n, 3)) * rng.uniform(0, 15, (n, 1))
    valid = np.ones(n, bool)
    expected = _reference(points, forces, valid, cam)
    got = np.asarray(render_contact_splat(points, forces, valid, cam, CFG))
    np.testing.assert_allclose(got, expected, atol=1e-5, rtol=0)
    assert expected[0].any() or expected[-1].any() or expected[:, 0].any() or expected[:, -1].any()


def _axis_camera(cfg=CFG):
    # Forward = world +x, left = world +y, up = world +z.
    return Camera(np.zeros(3), np.eye(3), 40.0, 40.0, (cfg.width - 1) / 2, (cfg.height - 1) / 2)


def test_single_contact_fills_its_disc_with_exactly_its_colour():
    cam = _axis_camera()
    force = np.array([[0.0, -3.0, 4.0]])  # |f| = 5 -> R = 0.5
    point = np.array([[1.0, 0.05, -0.02]])
    img = np.asarray(render_contact_splat(point, force, np.array([True]), cam, CFG))
    t = 5.0 / CFG.m_max
    radius = CFG.r_min + (CFG.r_max - CFG.r_min) * t**CFG.gamma
    uc = math.floor(cam.cx - cam.fx * 0.05 / 1.0 + 0.5)
    vc = math.floor(cam.cy - cam.fy * -0.02 / 1.0 + 0.5)
    rows, cols = np.mgrid[: CFG.height, : CFG.width]
    disc = (rows - vc) ** 2 + (cols - uc) ** 2 <= radius**2
    lit = img.any(axis=-1)
    np.testing.assert_array_equal(lit, disc)
    colour = img[disc]
    assert np.allclose(colour, colour[0], atol=1e-6)
    assert colour[0][0] == pytest.approx(0.5, abs=1e-6)
    # The force is right- and upward in the image: green > 0.5, blue < 0.5.
    assert colour[0][1] > 0.5 and colour[0][2] < 0.5
    assert np.all(img[~disc] == 0)


def test_nearer_of_two_overlapping_contacts_dominates():
    cam = _axis_camera()
    # Same ray (same pixel centre), different depths and colours.
    points = np.array([[0.5, 0.0, 0.0], [0.9, 0.0, 0.0]])
    forces = np.array([[0.0, -8.0, 0.0], [0.0, 0.0, 2.0]])
    img = np.asarray(render_contact_splat(points, forces, np.array([True, True]), cam, CFG))
    centre = img[int(math.floor(cam.cy + 0.5)), int(math.floor(cam.cx + 0.5))]
    near = np.array([0.8, 1.0, 0.5])
    far = np.array([0.2, 0.5, 0.0])
    w_near, w_far = math.exp(-0.5 / CFG.tau_depth), math.exp(-0.9 / CFG.tau_depth)
    np.testing.assert_allclose(centre, (w_near * near + w_far * far) / (w_near + w_far), atol=1e-6)
    assert np.linalg.norm(centre - near) < np.linalg.norm(centre - far)


@pytest.mark.parametrize(
    "force, green, blue",
    [
        ([0, -1, 0], 1.0, 0.5),  # world -y is camera right: +u
        ([0, 1, 0], 0.0, 0.5),  # left: -u
        ([0, 0, 1], 0.5, 0.0),  # up: -v (rows grow downward)
        ([0, 0, -1], 0.5, 1.0),  # down: +v
        ([1, 0, 0], 0.5, 0.5),  # along the optical axis: no image-plane direction
        ([0, 0, 0], 0.5, 0.5),  # zero force
    ],
)
def test_direction_encoding_of_axis_aligned_forces(force, green, blue):
    cam = _axis_camera()
    img = np.asarray(render_contact_splat(np.array([[1.0, 0.0, 0.0]]), 6.0 * np.array([force], float),
                                          np.array([True]), cam, CFG))
    pixel = img[int(math.floor(cam.cy + 0.5)), int(math.floor(cam.cx + 0.5))]
    np.testing.assert_allclose(pixel[1:], [green, blue], atol=1e-6)
    assert pixel[0] == pytest.approx(0.6 if any(force) else 0.0, abs=1e-6)


def test_dropped_contacts_contribute_nothing():
    rng = np.random.default_rng(3)
    cam = _camera(rng)
    points, forces, valid = _random_scene(rng, 24, cam)
    base = np.asarray(render_contact_splat(points, forces, valid, cam, CFG))
    extra_pts = np.stack([
        cam.position + cam.R_cw.T @ np.array([0.5, 0.0, 0.0]),  # valid=False
        cam.position + cam.R_cw.T @ np.array([CFG.x_min * 0.5, 0.0, 0.0]),  # before the near plane
        cam.position + cam.R_cw.T @ np.array([-0.5, 0.0, 0.0]),  # behind the camera
        cam.position + cam.R_cw.T @ np.array([0.5, 5.0, 0.0]),  # far outside the image
        np.array([np.nan, 0.0, 0.0]),  # non-finite position
        cam.position + cam.R_cw.T @ np.array([0.5, 0.01, 0.0]),  # non-finite force, below
    ])
    extra_f = np.ones((6, 3))
    extra_f[5] = [np.inf, 0, 0]
    extra_valid = np.array([False, True, True, True, True, True])
    got = jax.jit(render_contact_splat, static_argnames="cfg")(
        np.concatenate([points, extra_pts]), np.concatenate([forces, extra_f]),
        np.concatenate([valid, extra_valid]), cam, cfg=CFG)
    np.testing.assert_array_equal(np.asarray(got), base)
    nothing = render_contact_splat(extra_pts, extra_f, extra_valid, cam, CFG)
    assert float(jnp.abs(nothing).max()) == 0.0


def test_vmapped_and_batched_output_equals_per_frame_output():
    rng = np.random.default_rng(7)
    frames, n = 5, 16
    cams = [_camera(rng) for _ in range(frames)]
    scenes = [_random_scene(rng, n, c) for c in cams]
    points = np.stack([s[0] for s in scenes])
    forces = np.stack([s[1] for s in scenes])
    valid = np.stack([s[2] for s in scenes])
    cam_batch = Camera(*(np.stack([np.asarray(getattr(c, f), np.float64) for c in cams]) for f in Camera._fields))
    per_frame = np.stack([np.asarray(render_contact_splat(points[i], forces[i], valid[i], cams[i], CFG))
                          for i in range(frames)])
    vmapped = jax.vmap(lambda p, f, v, c: render_contact_splat(p, f, v, c, CFG))(points, forces, valid, cam_batch)
    np.testing.assert_allclose(np.asarray(vmapped), per_frame, atol=1e-6)
    batched = render_contact_splat(points, forces, valid, cam_batch, CFG)
    np.testing.assert_allclose(np.asarray(batched), per_frame, atol=1e-6)
    # Two leading axes (time, env) with one shared camera.
    grid = render_contact_splat(points.reshape(1, frames, n, 3).repeat(2, 0), forces.reshape(1, frames, n, 3).repeat(2, 0),
                                valid.reshape(1, frames, n).repeat(2, 0), cams[0], CFG)
    assert grid.shape == (2, frames, CFG.height, CFG.width, 3)
    np.testing.assert_allclose(np.asarray(grid[1, 0]), per_frame[0], atol=1e-6)


def _device_scenes(rng, frames, n, cfg):
    """``frames`` random scenes of ``n`` contacts as float32 device arrays ``(points, forces, valid,
    camera)``, plus the per-frame NumPy cameras (for the reference)."""
    cams = [_camera(rng, cfg) for _ in range(frames)]
    scenes = [_random_scene(rng, n, c, cfg) for c in cams]
    points, forces, valid = (jnp.asarray(np.stack([s[i] for s in scenes])) for i in range(3))
    cam = Camera(*(jnp.asarray(np.asarray(leaf), jnp.float32) for leaf in _stack_cameras(cams)))
    return points.astype(jnp.float32), forces.astype(jnp.float32), valid, cam, cams


def test_pallas_method_under_vmap_and_with_other_blocks_equals_its_batched_call():
    """The Pallas kernel (in the interpreter on a CPU) vmapped over frames, and with a smaller block
    than its default (more programs, each skipping more contacts), gives the batched call's images;
    a block that does not divide the image view is refused."""
    cfg = dataclasses.replace(CFG, height=16, width=32)  # few programs: the interpreter runs them one by one
    points, forces, valid, cam, _ = _device_scenes(np.random.default_rng(8), 3, 24, cfg)
    # Under jit: the interpreter's kernel run op by op is slower than its compile.
    batched = np.asarray(jax.jit(lambda *a: splat_module._render_pallas(*a, cfg))(points, forces, valid, cam))
    one = lambda p, f, v, c: splat_module._render_pallas(p[None], f[None], v[None], jax.tree_util.tree_map(
        lambda x: x[None], c), cfg)[0]
    np.testing.assert_allclose(np.asarray(jax.jit(jax.vmap(one))(points, forces, valid, cam)), batched, atol=1e-6)
    small = np.asarray(jax.jit(lambda *a: splat_module._render_pallas(*a, cfg, block=(4, 8)))(points, forces, valid, cam))
    np.testing.assert_allclose(small, batched, atol=1e-6)
    assert (batched > 0).any(axis=-1).sum() > 40
    with pytest.raises(ValueError, match="must divide"):
        splat_module._render_pallas(points, forces, valid, cam, cfg, block=(16, 64))


def test_row_band_ranges_hold_every_contact_that_reaches_a_band_and_only_a_contiguous_run():
    """``_row_band_ranges`` against a brute force: per band of rows, the contacts (in row order)
    whose centre is within ``reach`` rows of it are exactly ``order[start:end]``; masked contacts
    (zero depth weight) come last and fall in no range."""
    rng = np.random.default_rng(3)
    batch, n, height, block_rows, reach = 5, 40, 32, 8, 5.5
    v = rng.integers(-12, height + 12, size=(batch, n)).astype(np.int32)
    depth_weight = np.where(rng.uniform(size=(batch, n)) < 0.8, rng.uniform(0.1, 1.0, (batch, n)), 0.0)
    order, ranges = (np.asarray(x) for x in splat_module._row_band_ranges(
        jnp.asarray(v), jnp.asarray(depth_weight, jnp.float32), height, block_rows, reach))
    assert order.shape == (batch, n) and ranges.shape == (batch, height // block_rows, 2)
    for b in range(batch):
        assert sorted(order[b]) == list(range(n))
        active = depth_weight[b][order[b]] > 0
        assert not (active[1:] & ~active[:-1]).any()  # masked ones last
        rows = v[b][order[b]]
        assert (np.diff(rows[active]) >= 0).all()
        for i, (start, end) in enumerate(ranges[b]):
            lo, hi = i * block_rows, i * block_rows + block_rows - 1
            near = active & (rows >= lo - reach) & (rows <= hi + reach)
            assert set(np.flatnonzero(near)) == set(range(start, end)), (b, i)


def test_pallas_row_bands_give_the_images_of_walking_every_contact():
    """The banded kernel (each program walks only the contacts near its rows) renders the same
    images as the kernel that walks all N, on dense scenes where most contacts miss most bands, and
    with every contact masked (empty ranges)."""
    cfg = dataclasses.replace(CFG, height=32, width=16)
    points, forces, valid, cam, cams = _device_scenes(np.random.default_rng(21), 2, 64, cfg)
    render = jax.jit(lambda p, f, v, c, bands: splat_module._render_pallas(p, f, v, c, cfg, block=(8, 16),
                                                                             row_bands=bands), static_argnums=4)
    banded, flat = (np.asarray(render(points, forces, valid, cam, bands)) for bands in (True, False))
    assert (banded > 0).any(axis=-1).sum() > 60
    np.testing.assert_allclose(banded, flat, atol=1e-6)
    for i in range(2):
        expected = _reference(np.asarray(points[i]), np.asarray(forces[i]), np.asarray(valid[i]), cams[i], cfg)
        np.testing.assert_allclose(banded[i], expected, atol=1e-5, rtol=0)
    empty = np.asarray(render(points, forces, jnp.zeros_like(valid), cam, True))
    assert not empty.any()


def test_pallas_kernel_lowers_to_triton_for_a_gpu():
    """The kernel's dynamic loop bounds (the band ranges) lower through Pallas' Triton backend:
    lowering for CUDA on any machine emits the Triton custom call (Triton compiles it on a GPU)."""
    cfg = dataclasses.replace(CFG, height=32, width=32)
    points = jax.ShapeDtypeStruct((4, 16, 3), jnp.float32)
    valid = jax.ShapeDtypeStruct((4, 16), jnp.bool_)
    cam = Camera(jax.ShapeDtypeStruct((4, 3), jnp.float32), jax.ShapeDtypeStruct((4, 3, 3), jnp.float32),
                 *(jax.ShapeDtypeStruct((4,), jnp.float32) for _ in range(4)))
    fn = jax.jit(lambda p, f, v, c: splat_module._render_pallas(p, f, v, c, cfg, interpret=False))
    text = fn.trace(points, points, valid, cam).lower(lowering_platforms=("cuda",)).as_text()
    assert "triton" in text
    # Under vmap, as the simulator's recording step calls it per environment (the batching rule
    # adds a grid axis in front of the kernel's own).
    one = lambda p, f, v, c: splat_module._render_pallas(  # noqa: E731
        p[None], f[None], v[None], jax.tree_util.tree_map(lambda x: x[None], c), cfg, interpret=False)[0]
    text = jax.jit(jax.vmap(one)).trace(points, points, valid, cam).lower(lowering_platforms=("cuda",)).as_text()
    assert "triton" in text


def test_pallas_method_with_no_contacts_renders_black():
    cfg = dataclasses.replace(CFG, height=16, width=16)
    empty = np.zeros((2, 0, 3), np.float32)
    cam = _stack_cameras([_camera(np.random.default_rng(0))] * 2)
    got = np.asarray(splat_module._render_pallas(empty, empty, np.zeros((2, 0), bool),
                                                 Camera(*(jnp.asarray(x, jnp.float32) for x in cam)), cfg))
    assert got.shape == (2, 16, 16, 3) and not got.any()


def test_default_method_follows_the_backend(monkeypatch):
    if jax.default_backend() == "cpu":
        assert splat_module._default_method() == "loops"
    monkeypatch.setattr(splat_module.jax, "default_backend", lambda: "gpu")
    monkeypatch.setattr(splat_module, "on_cuda_gpu", lambda: True)
    assert splat_module._default_method() == "pallas"
    monkeypatch.setattr(splat_module, "on_cuda_gpu", lambda: False)
    assert splat_module._default_method() == "scatter"
    monkeypatch.setattr(splat_module.jax, "default_backend", lambda: "tpu")
    assert splat_module._default_method() == "scatter"


def test_check_contacts_rejects_bad_input_with_clear_errors():
    pts, frc, ok = np.zeros((4, 3)), np.zeros((4, 3)), np.ones(4, bool)
    check_contacts(pts, frc, ok)
    with pytest.raises(ValueError, match=r"points must have shape"):
        check_contacts(np.zeros((4, 2)), frc, ok)
    with pytest.raises(ValueError, match=r"forces must have the shape"):
        check_contacts(pts, np.zeros((5, 3)), ok)
    with pytest.raises(ValueError, match=r"valid must have shape"):
        check_contacts(pts, frc, np.ones(3, bool))
    with pytest.raises(ValueError, match=r"bool mask"):
        check_contacts(pts, frc, np.ones(4))
    bad = frc.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match=r"non-finite forces \(first at index \(2,\)"):
        check_contacts(pts, bad, ok)
    check_contacts(pts, bad, np.array([True, True, False, True]))  # an invalid slot may hold garbage
    with pytest.raises(ValueError, match=r"shape \(\.\.\., N, 3\)"):
        render_contact_splat(np.zeros((4, 2)), np.zeros((4, 2)), ok, _axis_camera(), CFG)
    with pytest.raises(ValueError, match=r"camera leading axes"):
        render_contact_splat(np.zeros((2, 4, 3)), np.zeros((2, 4, 3)), np.ones((2, 4), bool),
                             Camera(np.zeros((3, 3)), np.tile(np.eye(3), (3, 1, 1)), *[np.ones(3)] * 4), CFG)


@pytest.mark.parametrize("kwargs, message", [
    (dict(r_min=0.0), "r_min"), (dict(r_min=5.0, r_max=2.0), "r_max"), (dict(gamma=0.5), "gamma"),
    (dict(m_max=0.0), "m_max"), (dict(tau_depth=-1.0), "tau_depth"), (dict(x_min=0.0), "x_min"),
    (dict(seg_len_min=0.1, seg_len_max=0.05), "seg_len"), (dict(height=0), "image size"),
])
def test_invalid_config_is_rejected(kwargs, message):
    with pytest.raises(ValueError, match=message):
        SplatConfig(**kwargs)


def test_fit_m_max_is_the_quantile_of_valid_magnitudes():
    rng = np.random.default_rng(0)
    forces = rng.normal(size=(10, 30, 3)) * 4
    valid = rng.uniform(size=(10, 30)) < 0.6
    forces[~valid] = 1e6  # invalid slots must not count
    expected = np.quantile(np.linalg.norm(forces[valid], axis=-1), 0.9)
    assert fit_m_max(forces, valid, q=0.9) == pytest.approx(expected)
    with pytest.raises(ValueError, match="no valid contact"):
        fit_m_max(forces, np.zeros_like(valid))
    with pytest.raises(ValueError, match="q must be"):
        fit_m_max(forces, valid, q=1.5)


def test_splat_to_uint8_rounds_and_clips():
    out = np.asarray(splat_to_uint8(jnp.array([-0.1, 0.0, 0.5, 1 / 255 * 0.49, 1.0, 1.3])))
    np.testing.assert_array_equal(out, [0, 0, 128, 0, 255, 255])
    assert out.dtype == np.uint8


def test_camera_from_mujoco_matches_mujoco_renderer():
    """A red sphere rendered by MuJoCo lands where our projection puts its centre."""
    import mujoco
    xml = """<mujoco><visual><quality shadowsize="0" offsamples="0"/><global offwidth="96" offheight="72"/></visual>
    <worldbody><light pos="0 0 3" dir="0 0 -1"/>
    <camera name="c" pos="0.1 -0.3 0.8" xyaxes="0.8 0.6 0 -0.36 0.48 0.8" fovy="55"/>
    <geom type="sphere" size="0.02" pos="-0.19 0.22 0.42" rgba="1 0 0 1"/></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    height, width = 72, 96
    renderer = mujoco.Renderer(model, height, width)  # needs MUJOCO_GL=egl (set in conftest)
    renderer.update_scene(data, camera="c")
    img = renderer.render()
    renderer.close()
    ys, xs = np.nonzero((img[..., 0] > 120) & (img[..., 1] < 60) & (img[..., 2] < 60))
    assert len(xs) > 5
    cam = camera_from_mujoco(data.cam_xpos[0], data.cam_xmat[0], model.cam_fovy[0], height, width)
    x = np.asarray(cam.R_cw) @ (np.array([-0.19, 0.22, 0.42]) - np.asarray(cam.position))
    u = float(cam.cx) - float(cam.fx) * x[1] / x[0]
    v = float(cam.cy) - float(cam.fy) * x[2] / x[0]
    assert abs(xs.mean() - u) < 0.75 and abs(ys.mean() - v) < 0.75


def test_on_cuda_gpu_reads_the_default_back_end(monkeypatch):
    """``chronodreamer_jax.on_cuda_gpu``: False off a GPU; on a GPU, whether its client names CUDA
    (False where the client cannot tell)."""
    import chronodreamer_jax

    if jax.default_backend() == "cpu":
        assert chronodreamer_jax.on_cuda_gpu() is False

    class Client:
        def __init__(self, version):
            self.platform_version = version

    class Device:
        def __init__(self, client):
            self.client = client

    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    for version, expected in (("CUDA 12080", True), ("rocm 60342", False)):
        monkeypatch.setattr(jax, "devices", lambda v=version: [Device(Client(v))])
        assert chronodreamer_jax.on_cuda_gpu() is expected
    monkeypatch.setattr(jax, "devices", lambda: [Device(object())])  # no platform_version
    assert chronodreamer_jax.on_cuda_gpu() is False
    monkeypatch.setattr(jax, "default_backend", lambda: "tpu")
    assert chronodreamer_jax.on_cuda_gpu() is False
