"""Every scenario builds, respects MJX's limits, and jit-steps without NaN."""

import itertools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from chronodreamer_jax.sim import SCENARIOS, SimConfig, scenes
from chronodreamer_jax.sim.episode import make_scene, physics_substeps, sim_jit

CFG = SimConfig.demo()


def _collides(m, g1, g2):
    return bool((m.geom_contype[g1] & m.geom_conaffinity[g2]) or (m.geom_contype[g2] & m.geom_conaffinity[g1]))


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_scene_jit_steps_without_nan(scenario):
    scene = make_scene(scenario, CFG)
    m_mj = scene.mj_model
    # Meshes within MJX's convex limit; no arm self-contacts; the arm reaches the objects.
    assert all(m_mj.mesh_vertnum[i] <= 64 for i in range(m_mj.nmesh))
    arm = np.flatnonzero(scene.geom_is_arm)
    assert len(arm) >= 3
    assert not any(_collides(m_mj, a, b) for a, b in itertools.combinations(arm, 2))
    objects = np.flatnonzero(scene.geom_is_object)
    assert all(_collides(m_mj, a, o) for a in arm for o in objects)
    assert {"ego", "side"} <= {m_mj.camera(i).name for i in range(m_mj.ncam)}
    assert m_mj.nu == 4 and m_mj.opt.timestep == CFG.timestep

    m = scene.mjx_model
    qpos = np.array(m_mj.qpos0)
    qpos[:4] = scenes.Q_REST
    d = mjx.make_data(m).replace(qpos=jnp.asarray(qpos), ctrl=jnp.asarray(scenes.Q_REST, jnp.float32))
    assert d._impl.contact.dist.shape[0] <= CFG.max_contacts
    # Optimization level 0: half the compile time; these few steps need no speed.
    step = sim_jit(CFG.replace(compile_opt_level=0))(lambda d: jax.lax.fori_loop(0, 10, lambda _, x: mjx.step(m, x), d))
    for _ in range(10):  # 100 steps = 0.2 s
        d = step(d)
    assert np.isfinite(np.asarray(d.qpos)).all() and np.isfinite(np.asarray(d.qvel)).all()
    # Objects settle on the table (neither sink nor fly off).
    for body, spec in zip(scene.object_bodies, scene.spec.objects):
        z = float(d.xpos[body][2])
        assert abs(z - spec.rest_height) < 0.01, (spec.name, z)


def test_unknown_scenario_raises():
    with pytest.raises(ValueError, match="unknown scenario"):
        scenes.build_scene("box-only", max_contacts=8, timestep=0.002)
    with pytest.raises(ValueError):
        scenes.build_scene("flashlight-box", max_contacts=0, timestep=0.002)


def test_physics_substeps_equals_mjx_steps_then_forward():
    """The recording step's one-loop physics is mjx.step x n then mjx.forward, to float rounding."""
    scene = make_scene("flashlight-box", CFG)
    m = scene.mjx_model
    qpos = np.array(scene.mj_model.qpos0)
    qpos[:4] = scenes.Q_REST
    # The arm commanded away from rest, objects resting on the table: contacts and motion.
    d = mjx.make_data(m).replace(qpos=jnp.asarray(qpos), ctrl=jnp.asarray(scenes.Q_REST, jnp.float32) + 0.3)

    def both(d):
        reference = mjx.forward(m, jax.lax.fori_loop(0, 3, lambda _, x: mjx.step(m, x), d))
        return reference, physics_substeps(m, d, 3)

    reference, merged = sim_jit(CFG.replace(compile_opt_level=0))(both)(d)
    assert float(jnp.abs(merged.qpos - d.qpos).max()) > 1e-6  # it moved
    for name in ("qpos", "qvel", "qacc", "xpos", "site_xpos"):
        np.testing.assert_allclose(np.asarray(getattr(merged, name)), np.asarray(getattr(reference, name)),
                                   rtol=1e-5, atol=1e-6, err_msg=name)
    np.testing.assert_allclose(np.asarray(merged._impl.efc_force), np.asarray(reference._impl.efc_force),
                               rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="substeps"):
        physics_substeps(m, d, -1)
