"""A fake simulator backend for the dataset tests (no MJX): random arrays of the real keys/shapes.

It follows the contract of ``chronodreamer_jax.sim``: ``SimConfig`` (frozen dataclass with
``demo()``/``paper()``), ``SCENARIOS`` and ``record_episodes(scenario, cfg, seeds, progress)``.
"""

from __future__ import annotations

import dataclasses
import zlib

import numpy as np

SCENARIOS = ("flashlight-box", "flashlight-coca", "waterbottle-coca", "fea-flashlight")


@dataclasses.dataclass(frozen=True)
class FakeSplat:
    height: int = 8
    width: int = 8
    m_max: float = 20.0


@dataclasses.dataclass(frozen=True)
class FakeSimConfig:
    image_size: int = 8
    frames_per_episode: int = 6
    frame_rate: float = 20.0
    substeps_per_frame: int = 25
    timestep: float = 0.002
    max_contacts: int = 5
    batch_size: int = 2
    friction_range: tuple = (0.3, 1.0)
    solver: str = "Newton"
    splat: FakeSplat = FakeSplat()

    @classmethod
    def demo(cls):
        return cls()

    @classmethod
    def paper(cls):
        return cls(image_size=16, splat=FakeSplat(16, 16))


def fake_episode(seed: int, scenario: str = "flashlight-box", frames: int = 6, size: int = 8,
                 contacts: int = 5, frictions: int = 3) -> dict:
    """A deterministic random episode with every layout field (valid-consistent contact modes)."""
    rng = np.random.default_rng([int(seed), zlib.crc32(scenario.encode())])
    t, h, c = frames, size, contacts
    valid = rng.random((t, c)) < 0.4
    force = rng.normal(size=(t, c, 3)).astype(np.float32) * valid[..., None]
    return {
        "rgb_ego": rng.integers(0, 256, (t, h, h, 3), dtype=np.uint8),
        "rgb_side": rng.integers(0, 256, (t, h, h, 3), dtype=np.uint8),
        "contact_splat": rng.integers(0, 256, (t, h, h, 3), dtype=np.uint8),
        "q": rng.normal(size=(t, 4)).astype(np.float32),
        "qdot": rng.normal(size=(t, 4)).astype(np.float32),
        "action": rng.normal(size=(t, 3)).astype(np.float32),
        "ee_target": rng.normal(size=(t, 3)).astype(np.float32),
        "contact_pos": rng.normal(size=(t, c, 3)).astype(np.float32),
        "contact_force": force,
        "contact_valid": valid,
        "contact_mode": np.where(valid, rng.integers(1, 4, (t, c)), 0).astype(np.int8),
        "contact_bodies": rng.integers(0, 9, (t, c, 2)).astype(np.int32),
        "collision": rng.random(t) < 0.3,
        "friction": rng.random((t, frictions)).astype(np.float32),
        "cam_pos": rng.normal(size=(t, 3)).astype(np.float32),
        "cam_R_cw": np.tile(np.eye(3, dtype=np.float32), (t, 1, 1)),
        "intrinsics": np.tile(np.float32([40.0, 40.0, size / 2, size / 2]), (t, 1)),
    }


class FakeBackend:
    """Records its calls; ``fail_on_call=k`` raises on the k-th call (0-based)."""

    SCENARIOS = SCENARIOS
    SimConfig = FakeSimConfig

    def __init__(self, fail_on_call: int | None = None):
        self.calls: list[tuple[str, tuple]] = []
        self.fail_on_call = fail_on_call

    def record_episodes(self, scenario, cfg, seeds, progress=None):
        if self.fail_on_call is not None and len(self.calls) == self.fail_on_call:
            self.calls.append((scenario, tuple(seeds)))
            raise RuntimeError("simulated crash in record_episodes")
        self.calls.append((scenario, tuple(seeds)))
        used = [s + 1 if s % 5 == 0 else s for s in seeds]  # "re-draw" seeds divisible by 5
        episodes = []
        for k, seed in enumerate(used):
            episodes.append(fake_episode(seed, scenario, cfg.frames_per_episode, cfg.image_size, cfg.max_contacts))
            if progress is not None:
                progress(cfg.frames_per_episode)  # an increment, as the real record_episodes
        info = {"diverged_redraws": sum(s % 5 == 0 for s in seeds), "seeds": used, "frame_rate": cfg.frame_rate,
                "solver": cfg.solver, "diverged_seeds": [s for s in seeds if s % 5 == 0],
                "diverged_episodes": [[i, 0] for i, s in enumerate(seeds) if s % 5 == 0],
                "sim_seconds": float(len(self.calls)), "collision_fraction": 0.5}
        return episodes, info


class SlowBackend(FakeBackend):
    """Touches ``marker`` and then sleeps in its ``stall_on_call``-th call (for kill tests)."""

    def __init__(self, marker, stall_on_call: int):
        super().__init__()
        self.marker, self.stall_on_call = marker, stall_on_call

    def record_episodes(self, scenario, cfg, seeds, progress=None):
        if len(self.calls) == self.stall_on_call:
            import pathlib
            import time

            pathlib.Path(self.marker).touch()
            time.sleep(60)
        return super().record_episodes(scenario, cfg, seeds, progress)
