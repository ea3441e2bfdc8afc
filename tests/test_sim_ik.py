"""Damped-least-squares IK in JAX: reachable targets to < 1 mm, batched."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from chronodreamer_jax.sim import ik, scenes


def test_ik_reaches_reachable_targets_batched():
    mj_model, m, site, _ = ik.arm_model()
    rng = np.random.default_rng(0)
    q_rest = np.asarray(scenes.Q_REST)
    lo, hi = mj_model.jnt_range[:, 0], mj_model.jnt_range[:, 1]
    q_true = np.clip(q_rest + rng.uniform(-0.5, 0.5, (32, 4)), lo, hi).astype(np.float32)
    targets = jax.vmap(lambda q: ik.tip_position(m, q, site))(jnp.asarray(q_true))
    solve = jax.jit(jax.vmap(lambda t: ik.solve_ik(t, jnp.asarray(q_rest, jnp.float32), iterations=40)))
    q, err = solve(targets)
    # Check with MuJoCo C forward kinematics, not only the solver's own error.
    d = mujoco.MjData(mj_model)
    for qi, ti, ei in zip(np.asarray(q), np.asarray(targets), np.asarray(err)):
        d.qpos[:] = qi
        mujoco.mj_kinematics(mj_model, d)
        assert np.linalg.norm(d.site_xpos[site] - ti) < 1e-3
        assert ei < 1e-3
        assert (qi >= lo - 1e-6).all() and (qi <= hi + 1e-6).all()


def test_ik_arm_matches_scene_arm():
    """The arm-only IK model has the kinematics of the arm inside every scene."""
    mj_arm, _, site_arm, _ = ik.arm_model()
    spec = scenes.build_scene("fea-flashlight", max_contacts=8, timestep=0.002)
    mj_scene = mujoco.MjModel.from_xml_string(spec.xml)
    da, ds = mujoco.MjData(mj_arm), mujoco.MjData(mj_scene)
    for q in ([0.0, -0.7, 1.2, 1.07], [0.4, 0.1, 0.6, -0.3]):
        da.qpos[:] = q
        ds.qpos[:4] = q
        mujoco.mj_kinematics(mj_arm, da)
        mujoco.mj_kinematics(mj_scene, ds)
        np.testing.assert_allclose(da.site_xpos[site_arm], ds.site("tip").xpos, atol=1e-9)
