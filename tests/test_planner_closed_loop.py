"""The closed loop in MJX: history handed to the rollout (RGB, joints, actions, contact splats),
gating with a scripted judge, retreats, metrics. A short flashlight-box episode (one MJX compile)."""

import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from chronodreamer_jax import splat as splat_lib
from chronodreamer_jax.planner.closed_loop import ClosedLoopConfig, run_episode, sim_functions
from chronodreamer_jax.planner.judges import ScriptedJudge
from chronodreamer_jax.planner.loop import PlannerConfig
from chronodreamer_jax.sim import SimConfig
from chronodreamer_jax.sim import episode as ep
from chronodreamer_jax.sim.render import EpisodeRenderer

SCENARIO = "flashlight-box"
# Optimization level 0: half the MJX compile time; these few steps need no speed.
CFG = SimConfig.demo().replace(settle_frames=4, compile_opt_level=0)
T_H, T_F, N = 2, 2, 4


@pytest.fixture(scope="module")
def sim():
    return sim_functions(SCENARIO, CFG, T_F, N)


def _recording_factory(seen):
    def factory(rgb, q, a, splats):
        seen.append({"rgb": rgb, "q": q, "a": a, "splats": splats})

        def rollout(key, cands):
            n, t_f = cands.shape[:2]
            shape = (n, t_f, CFG.image_size, CFG.image_size, 3)
            return jnp.zeros(shape), jnp.zeros(shape)

        return rollout

    return factory


def test_step_record_splat_is_the_ego_camera_splat_of_the_frames_contacts(sim):
    params, carry = sim.init(jnp.asarray(ep.seed_key(3)))
    carry, rec = sim.step(params, carry, jnp.zeros(3))
    d = carry.d
    m = ep.episode_model(sim.scene, params)
    con = ep.extract_contacts(m, d, sim.scene.geom_is_arm, sim.scene.geom_is_object, CFG.max_contacts,
                              CFG.slip_speed, CFG.separating_speed)
    cam = splat_lib.camera_from_mujoco(np.asarray(d.cam_xpos[sim.scene.ego_cam]), np.asarray(d.cam_xmat[sim.scene.ego_cam]),
                                       float(sim.scene.mj_model.cam_fovy[sim.scene.ego_cam]), CFG.image_size, CFG.image_size)
    expected = np.asarray(splat_lib.splat_to_uint8(splat_lib.render_contact_splat(con.pos, con.force, con.valid, cam, CFG.splat)))
    assert rec.splat.dtype == np.uint8 and rec.splat.shape == (CFG.image_size, CFG.image_size, 3)
    assert np.abs(expected.astype(int) - np.asarray(rec.splat).astype(int)).max() <= 1
    # The batched step (oracle replays, copies of the real environment) renders no splats.
    _, recs = sim.step_batch(params, sim._tile(carry), jnp.zeros((N, 3)))
    assert recs.splat is None and np.shape(recs.collision) == (N,)


def test_gated_episode_hands_the_history_to_the_rollout_and_retreats_when_all_rejected(sim):
    seen = []
    planner_cfg = PlannerConfig(num_candidates=N, horizon=T_F, max_attempts=3)
    loop_cfg = ClosedLoopConfig(frames=4, warmup_frames=T_H, execute_frames=2, gate=True, oracle_labels=False)
    judge = ScriptedJudge([[True] * N])  # every candidate unsafe: three attempts, then a retreat
    with EpisodeRenderer(sim.scene.mj_model, CFG.image_size, cameras=("ego",)) as renderer:
        out = run_episode(sim, CFG, 5, _recording_factory(seen), judge, planner_cfg, loop_cfg, T_H, renderer,
                          key=jax.random.PRNGKey(0))
        off = run_episode(sim, CFG, 5, _recording_factory([]), judge, planner_cfg,
                          ClosedLoopConfig(frames=4, warmup_frames=T_H, execute_frames=2, gate=False,
                                           oracle_labels=False), T_H, renderer, key=jax.random.PRNGKey(0))
    assert seen, "the gate never asked for a rollout"
    h = seen[0]
    assert h["rgb"].shape == (T_H, CFG.image_size, CFG.image_size, 3) and h["rgb"].dtype == np.uint8
    assert h["splats"].shape == h["rgb"].shape and h["splats"].dtype == np.uint8
    assert h["q"].shape == (T_H, 4) and h["a"].shape == (T_H, 3)
    assert out["retreats"] >= 1 and judge.calls == 3 * len(seen)
    assert out["frames"] == 4 and 0.0 <= out["collision_rate"] <= 1.0 and len(out["plan_latency_s"]) == len(seen)
    assert off["retreats"] == 0 and not off["plan_latency_s"]
    # The example kept for a picture: the first planning step, whose first round was all rejected.
    ex = out["example"]
    assert ex["rejected"] and ex["retreat"] and ex["attempts"] == 3 and ex["frame"] == T_H
    np.testing.assert_array_equal(ex["history_rgb"], seen[0]["rgb"])
    assert ex["pred_splat"].shape == (N, T_F, CFG.image_size, CFG.image_size, 3) and ex["pred_rgb"].shape == ex["pred_splat"].shape
    assert ex["unsafe"].tolist() == [True] * N and ex["score"].shape == (N,) and ex["oracle"] is None
    assert off["example"] is None
    assert out["accepted_in_round"] == [0] * len(seen) and off["accepted_in_round"] == []  # every step retreated
    assert out["progress_m"] > 0 and off["progress_m"] > 0


def test_precompile_leaves_nothing_for_the_first_episode_to_compile(caplog):
    """``SimFunctions.precompile`` compiles the pieces an episode calls, with the shapes it calls
    them with: the episode's own calls then compile none of them. (A batch of 2: a fresh
    ``sim_functions`` entry, so nothing is compiled before ``precompile``.)"""
    sim = sim_functions(SCENARIO, CFG, T_F, 2)
    names = ("jit(init)", "jit(step_batch)", "jit(nominal)", "jit(<lambda>)")

    def compiled(log):
        return [n for n in names if f"Finished XLA compilation of {n}" in log]

    with caplog.at_level(logging.WARNING), jax.log_compiles():
        sim.precompile()
    assert compiled(caplog.text) == list(names)  # each compiled once, here
    caplog.clear()
    with caplog.at_level(logging.WARNING), jax.log_compiles():
        params, carry = sim.init(jnp.asarray(ep.seed_key(1)))  # init_fn, then step_batch to settle
        commands, _ = sim.nominal(params, carry, jax.random.PRNGKey(0), carry.ou_x)
        carry, rec = sim.step(params, carry, jnp.asarray(commands[0]))
        hits = sim.replay(params, carry, np.zeros((2, T_F, 3), np.float32))
    assert compiled(caplog.text) == []
    assert rec.splat.shape == (CFG.image_size, CFG.image_size, 3) and hits.shape == (2,)
