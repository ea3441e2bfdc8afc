"""``record_episodes``: the episode API the dataset writer calls."""

from __future__ import annotations

import time
from typing import Callable, Sequence

import numpy as np

from chronodreamer_jax.sim import scenes
from chronodreamer_jax.sim.config import SimConfig
from chronodreamer_jax.sim.episode import (
    FIELDS, N_FRICTION, derived_seed, field_shapes, make_scene, simulate_batch,
)
from chronodreamer_jax.sim.render import EpisodeRenderer


def record_episodes(scenario: str, cfg: SimConfig, seeds: Sequence[int],
                    progress: Callable[[int], None] | None = None):
    """Simulates and records one episode per seed (batched: ``vmap`` over ``cfg.batch_size`` seeds).

    Args:
      scenario: one of :data:`chronodreamer_jax.sim.SCENARIOS`.
      cfg: a :class:`SimConfig`.
      seeds: episode seeds (ints in ``[0, 2**64)``); the same seed gives identical arrays.
      progress: optional callback ``progress(n)`` called with the number of episode-frames
        simulated since its previous call (an increment: pass ``tqdm.update``). Frames of a
        diverged episode are reported too (they were computed), so the sum can exceed
        ``len(seeds) * T`` by the redraws' frames.

    Returns:
      ``(episodes, info)``. ``episodes[i]`` (for ``seeds[i]``, or its replacement if it
      diverged) is a dict of numpy arrays, T = ``cfg.frames_per_episode``, H = ``image_size``,
      C = ``max_contacts``, F = 3:

      - ``rgb_ego``, ``rgb_side``: (T, H, H, 3) uint8 ego / side camera RGB.
      - ``contact_splat``: (T, H, H, 3) uint8, ``round(255 * I)`` of the ego camera's splat of
        the frame's valid contacts.
      - ``q``, ``qdot``: (T, 4) float32 arm joint positions (rad) and velocities (rad/s).
      - ``action``: (T, 3) float32 joystick command (post-processed OU state).
      - ``ee_target``: (T, 3) float32 end-effector target p after the frame's update (m, world).
      - ``contact_pos``: (T, C, 3) float32 world contact points (0 where invalid).
      - ``contact_force``: (T, C, 3) float32 world force on body 2 from body 1 (N; normal +
        friction; ``mj_contactForce`` rotated to world).
      - ``contact_valid``: (T, C) bool.
      - ``contact_mode``: (T, C) int8, 0 none, 1 sticking, 2 sliding, 3 separating (thresholds
        ``cfg.slip_speed``, ``cfg.separating_speed``; see ``sim.contacts``).
      - ``contact_bodies``: (T, C, 2) int32 MuJoCo body ids (geom 1's, geom 2's); 0 where invalid.
      - ``collision``: (T,) bool, any arm geom touching an object (a free object or a beam).
      - ``friction``: (T, 3) float32 sliding friction of (table, arm, objects); constant in an
        episode. A contact uses the max of its two geoms' values.
      - ``cam_pos``: (T, 3) float32 ego camera centre; ``cam_R_cw``: (T, 3, 3) float32 world ->
        camera rotation (rows forward, left, up); ``intrinsics``: (T, 4) float32
        ``(fx, fy, cx, cy)`` pixels, the :class:`chronodreamer_jax.splat.Camera` convention.

      ``info``: ``scenario``, ``seeds`` (the seeds actually simulated, one per episode),
      ``requested_seeds``, ``diverged_redraws`` (int: episodes discarded for non-finite state),
      ``diverged_seeds``, ``diverged_episodes`` (per diverged seed, ``[i, attempt]``: the index
      in ``seeds`` it was drawn for and how many draws of that episode diverged before it),
      ``frame_rate``, ``frames_per_episode``, ``substeps_per_frame``,
      ``timestep``, ``image_size``, ``max_contacts``, ``friction_names``, ``body_names``
      (index -> name, for ``contact_bodies``), ``fields`` (name -> (shape, dtype str)),
      ``collision_fraction`` (over all recorded frames), ``sim_seconds``, ``render_seconds``.

    Raises:
      ValueError: unknown scenario, empty/invalid seeds.
      RuntimeError: an episode still diverged after ``cfg.max_redraws`` derived seeds.
      chronodreamer_jax.sim.render.RenderUnavailable: ``cfg.render`` and no GL context.
    """
    if scenario not in scenes.SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; known: {', '.join(scenes.SCENARIOS)}")
    if not isinstance(cfg, SimConfig):
        raise ValueError(f"cfg must be a SimConfig, got {type(cfg).__name__}")
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("need at least one seed")
    for s in seeds:
        if not 0 <= s < 2**64:
            raise ValueError(f"seeds must be in [0, 2**64), got {s}")
    scene = make_scene(scenario, cfg)
    T, H = cfg.frames_per_episode, cfg.image_size
    episodes: list = [None] * len(seeds)
    used = list(seeds)
    attempts = [0] * len(seeds)
    diverged: list = []
    diverged_episodes: list = []
    pending = list(range(len(seeds)))
    renderer = EpisodeRenderer(scene.mj_model, H) if cfg.render else None
    sim_s = render_s = 0.0
    try:
        while pending:
            batch, pending = pending[: cfg.batch_size], pending[cfg.batch_size :]
            t0 = time.perf_counter()
            records, friction, finite = simulate_batch(scenario, cfg, [used[i] for i in batch], progress)
            sim_s += time.perf_counter() - t0
            for j, i in enumerate(batch):
                if not finite[j]:
                    diverged.append(used[i])
                    diverged_episodes.append([i, attempts[i]])
                    attempts[i] += 1
                    if attempts[i] > cfg.max_redraws:
                        raise RuntimeError(
                            f"{scenario}: seed {seeds[i]} diverged {attempts[i]} times (last seed {used[i]}); "
                            "lower the timestep or raise the solver iterations"
                        )
                    used[i] = derived_seed(seeds[i], attempts[i])
                    pending.append(i)
                    continue
                ep = {k: records[k][j] for k in records if k != "qpos"}
                ep["friction"] = np.repeat(friction[j][None].astype(np.float32), T, axis=0)
                t1 = time.perf_counter()
                if renderer is not None:
                    rgb = renderer.render(records["qpos"][j])
                    ep["rgb_ego"], ep["rgb_side"] = rgb["ego"], rgb["side"]
                else:
                    ep["rgb_ego"] = np.zeros((T, H, H, 3), np.uint8)
                    ep["rgb_side"] = np.zeros((T, H, H, 3), np.uint8)
                render_s += time.perf_counter() - t1
                episodes[i] = {k: np.ascontiguousarray(ep[k], dtype=FIELDS[k][1]) for k in FIELDS}
    finally:
        if renderer is not None:
            renderer.close()
    m = scene.mj_model
    info = {
        "scenario": scenario,
        "seeds": used,
        "requested_seeds": seeds,
        "diverged_redraws": len(diverged),
        "diverged_seeds": diverged,
        "diverged_episodes": diverged_episodes,
        "frame_rate": cfg.frame_rate,
        "frames_per_episode": T,
        "substeps_per_frame": cfg.substeps_per_frame,
        "timestep": cfg.timestep,
        "image_size": H,
        "max_contacts": cfg.max_contacts,
        "friction_names": ["table", "arm", "objects"][:N_FRICTION],
        "body_names": [m.body(i).name for i in range(m.nbody)],
        "fields": {k: (list(shape), np.dtype(dt).name) for k, (shape, dt) in field_shapes(cfg).items()},
        "collision_fraction": float(np.mean([e["collision"].mean() for e in episodes])),
        "sim_seconds": sim_s,
        "render_seconds": render_s,
    }
    return episodes, info
