"""Closed-loop evaluation of the planner in MJX, and the oracle judge.

The operator is the paper's OU joystick: each world-model period it proposes ``T_f`` nominal
commands (an OU continuation from its current state). With the gate off those are executed; with
the gate on, :func:`~chronodreamer_jax.planner.loop.plan_step` may replace them by a safe
candidate or a retreat. The executed command moves the end-effector target (``p <- clip_P(p +
v_scale u dt)``), IK turns it into joint targets and MJX steps the physics, exactly as in data
generation. Per frame the simulator's own contacts say whether the arm touches an object: the
ground truth of the collision rate. The :class:`OracleJudge` replays candidates from the true
simulator state (a vmapped ``lax.scan`` over candidates and frames) for the judges' precision,
recall and AUROC.

Dimension keys: N = candidates, T_f = planned frames, T_h = history frames.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from chronodreamer_jax.planner.judges import Candidates, Verdict
from chronodreamer_jax.planner.loop import PlannerConfig, plan_step
from chronodreamer_jax.sim import episode as ep
from chronodreamer_jax.sim import scenes
from chronodreamer_jax.sim.config import SimConfig
from chronodreamer_jax.sim.contacts import extract_contacts
from chronodreamer_jax.sim.ik import solve_ik
from chronodreamer_jax.sim.joystick import joystick_step, update_target


class StepRecord(NamedTuple):
    qpos: jax.Array  # (nq,)
    q: jax.Array  # (4,) arm joints
    tip: jax.Array  # (3,) tool tip, world
    collision: jax.Array  # () arm-object contact
    finite: jax.Array  # () state finite
    contacts: object  # the frame's arm-object contacts (``extract_contacts``)
    # (H, W, 3) uint8 contact splat in the ego camera, as the dataset records it; rendered for the
    # real environment only (``SimFunctions.step``), None from the batched step.
    splat: jax.Array | None = None


def _ou_params(cfg: SimConfig, params: ep.EpisodeParams):
    return ep.ou_params(cfg, params.workspace_lo, params.workspace_hi, params.ou_mu)


def command_step(scene: ep.Scene, cfg: SimConfig, m: mjx.Model, params: ep.EpisodeParams, carry: ep.FrameCarry,
                 command):
    """One frame driven by a given joystick ``command`` (3,): target update, IK, substeps.

    The record has no splat: the batch of environments stepped together is mostly oracle replays
    and copies of the real environment, whose splats nobody reads."""
    ou = _ou_params(cfg, params)
    target = update_target(carry.target, command, ou)
    q_target, _ = solve_ik(target, carry.q_target, cfg.ik_iterations, cfg.ik_damping, cfg.ik_nullspace_gain)
    d = ep.physics_substeps(m, carry.d.replace(ctrl=q_target), cfg.substeps_per_frame)
    con = extract_contacts(m, d, scene.geom_is_arm, scene.geom_is_object, cfg.max_contacts, cfg.slip_speed,
                           cfg.separating_speed)
    finite = jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
    record = StepRecord(d.qpos, d.qpos[scenes.ARM_QPOS], d.site_xpos[scene.tip_site], con.collision, finite, con)
    return carry._replace(d=d, target=target, q_target=q_target), record


# Tiling a state to the batch and taking row 0 back, as one jit each: op by op, every leaf of
# mjx.Data (~130 shapes) compiled its own broadcast or slice, ~4 s on the 2-core CPU per scenario.
@functools.partial(jax.jit, static_argnums=1)
def _tile_tree(tree, batch: int):
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + jnp.shape(x)), tree)


@jax.jit
def _first_row(tree):
    return jax.tree_util.tree_map(lambda x: x[0], tree)


@dataclasses.dataclass
class SimFunctions:
    """The jitted simulator pieces of one scenario, compiled once and reused by every seed.

    Everything that steps physics goes through one vmapped step over ``batch`` environments: the
    oracle replays ``batch`` candidates with it, and the real environment is its row 0 (the other
    rows repeat it). One MJX compile per scenario instead of three: on a 2-core CPU a compile of
    the MJX step costs 15-60 s, a batch of 8 environments costs little more than one per frame.
    """

    scene: ep.Scene
    batch: int
    init_fn: object  # raw_key (2,) uint32 -> (params, carry) before settling
    step_batch: object  # (params, carries (batch), commands (batch, 3)) -> (carries, StepRecord (batch))
    nominal: object  # (params, carry, key, ou_x) -> (commands (T_f, 3), OU states after each (T_f, 3))
    settle_frames: int
    splat_fn: object  # (mjx.Data, contacts) -> (H, W, 3) uint8 ego contact splat of one environment

    def _tile(self, tree):
        return _tile_tree(tree, self.batch)

    def precompile(self) -> None:
        """Compiles ``init_fn``, ``step_batch``, ``nominal`` and ``splat_fn`` for this batch
        without running them. JAX keeps the executables in its compilation cache, so the first
        episode only traces. Meant for a background thread (XLA compiles with the GIL released):
        the MJX step's compile (~12 s on the 2-core CPU) then overlaps the rollout's."""
        raw = jax.ShapeDtypeStruct((2,), jnp.uint32)
        params, carry = jax.eval_shape(self.init_fn, raw)
        carries = jax.eval_shape(self._tile, carry)
        commands = jax.ShapeDtypeStruct((self.batch, 3), jnp.float32)
        _, recs = jax.eval_shape(self.step_batch, params, carries, commands)
        contacts = jax.eval_shape(lambda r: _first_row(r).contacts, recs)
        self.init_fn.lower(raw).compile()
        self.step_batch.lower(params, carries, commands).compile()
        self.nominal.lower(params, carry, raw, carry.ou_x).compile()
        self.splat_fn.lower(carry.d, contacts).compile()

    def init(self, raw_key):
        params, carry = self.init_fn(raw_key)
        for _ in range(self.settle_frames):  # settling records nothing: no splat
            carry, _ = self._step_one(params, carry, jnp.zeros(3))
        return params, carry

    def _step_one(self, params, carry, command):
        carries, recs = self.step_batch(params, self._tile(carry), jnp.broadcast_to(command, (self.batch, 3)))
        return _first_row((carries, recs))

    def step(self, params, carry, command):
        """The real environment: one frame with ``command`` -> ``(carry, StepRecord)``."""
        carry, rec = self._step_one(params, carry, command)
        return carry, rec._replace(splat=self.splat_fn(carry.d, rec.contacts))

    def replay(self, params, carry, candidates_NFA):
        """``(N <= batch, T_f, 3)`` candidates from the true state -> ``(N,)`` arm-object contact."""
        candidates_NFA = np.asarray(candidates_NFA, np.float32)
        n = len(candidates_NFA)
        if n > self.batch:
            raise ValueError(f"replay of {n} candidates with a batch of {self.batch}")
        padded = np.concatenate([candidates_NFA, np.repeat(candidates_NFA[:1], self.batch - n, 0)])
        carries = self._tile(carry)
        hit = np.zeros(self.batch, bool)
        for f in range(padded.shape[1]):
            carries, recs = self.step_batch(params, carries, jnp.asarray(padded[:, f]))
            hit |= np.asarray(recs.collision)
        return hit[:n]


@functools.lru_cache(maxsize=None)
def sim_functions(scenario: str, cfg: SimConfig, horizon: int, batch: int = 8) -> SimFunctions:
    scene = ep.make_scene(scenario, cfg)
    jit = ep.sim_jit(cfg)

    @jit
    def init(raw_key):
        params, carry, _ = ep.init_episode(scene, cfg, jax.random.wrap_key_data(raw_key, impl="threefry2x32"))
        return params, carry

    @jit
    def step_batch(params, carries, commands):
        m = ep.episode_model(scene, params)
        return jax.vmap(lambda c, u: command_step(scene, cfg, m, params, c, u))(carries, commands)

    @jit
    def nominal(params, carry, key, ou_x):
        """The operator's next ``horizon`` OU joystick commands from its state ``ou_x``."""
        ou = _ou_params(cfg, params)

        def body(c, k):
            x, p = c
            x, command, p = joystick_step(k, x, p, ou)
            return (x, p), (command, x)

        keys = jax.random.split(key, horizon)
        _, (commands, xs) = jax.lax.scan(body, (ou_x, carry.target), keys)
        return commands, xs

    splat_fn = jit(lambda d, con: ep.ego_contact_splat(scene, cfg, d, con))
    return SimFunctions(scene, batch, init, step_batch, nominal, cfg.settle_frames, splat_fn)


@dataclasses.dataclass
class OracleJudge:
    """Evaluation only: a candidate is unsafe iff replaying it in MJX from the true state makes
    the arm touch an object. Set ``state`` (``(params, carry)``) before each call."""

    sim: SimFunctions
    state: tuple | None = None
    needs_rgb = False  # it replays the actions, it looks at no prediction

    def __call__(self, candidates: Candidates) -> Verdict:
        if self.state is None or candidates.actions is None:
            raise ValueError("OracleJudge needs the simulator state and the candidates' actions")
        collided = self.sim.replay(*self.state, candidates.actions)
        return Verdict(unsafe=collided, score=collided.astype(np.float32))


@dataclasses.dataclass(frozen=True)
class ClosedLoopConfig:
    """One closed-loop run.

    Attributes:
      frames: controlled frames after the warm-up.
      warmup_frames: frames of nominal commands before planning starts (>= T_h for a history).
      execute_frames: frames of a plan executed before replanning (<= T_f).
      gate: plan with the judge (True) or execute the nominal commands (False).
      oracle_labels: also replay every judged candidate with the oracle (judge precision/recall).
    """

    frames: int = 24
    warmup_frames: int = 4
    execute_frames: int = 2
    gate: bool = True
    oracle_labels: bool = True


def run_episode(sim: SimFunctions, sim_cfg: SimConfig, seed: int, rollout_factory, judge, planner_cfg: PlannerConfig,
                loop_cfg: ClosedLoopConfig, history_frames: int, renderer, key=None) -> dict:
    """One seed in closed loop; returns per-frame flags, distances, decisions (``accepted_in_round``:
    per planning step the round whose candidate was taken, 0 for a retreat) and judge labels, and
    under ``example`` (NumPy arrays, not JSON) the first planning step whose first round the judge
    rejected a candidate of, or else the first planning step (``judged_example``; None with the
    gate off).

    Args:
      rollout_factory: ``(history_rgb (T_h,H,W,3) uint8, history_joints (T_h,J), history_actions
        (T_h,3), history_splats (T_h,H,W,3) uint8) -> rollout(key, candidates)`` for :func:`plan_step`
        (e.g. from ``planner.rollout.make_rollout``).
      renderer: a ``sim.render.EpisodeRenderer`` with the ego camera.
    """
    key = jax.random.PRNGKey(seed) if key is None else key
    params, carry = sim.init(jnp.asarray(ep.seed_key(seed)))
    ou_x = carry.ou_x
    rgb_hist, q_hist, a_hist, splat_hist = [], [], [], []
    collisions, tips, latencies, retreats, judged, rounds = [], [], [], 0, [], []
    example = None
    plan, plan_pos = None, 0
    total = loop_cfg.warmup_frames + loop_cfg.frames
    for frame in range(total):
        if plan is None or plan_pos >= len(plan):
            key, k_nom, k_plan = jax.random.split(key, 3)
            nominal, ou_states = sim.nominal(params, carry, k_nom, ou_x)
            nominal = np.asarray(nominal)
            if isinstance(judge, OracleJudge):
                judge.state = (params, carry)
            if loop_cfg.gate and frame >= loop_cfg.warmup_frames:
                history_rgb = np.stack(rgb_hist[-history_frames:])
                rollout = rollout_factory(history_rgb, np.stack(q_hist[-history_frames:]),
                                          np.stack(a_hist[-history_frames:]), np.stack(splat_hist[-history_frames:]))
                t0 = time.perf_counter()
                decision = plan_step(k_plan, nominal, rollout, judge, history_rgb, planner_cfg)
                latencies.append(time.perf_counter() - t0)
                rounds.append(0 if decision.retreat else int(decision.attempts))
                labels = [sim.replay(params, carry, cands) if loop_cfg.oracle_labels else None
                          for cands in decision.candidates]
                for verdict, label in zip(decision.verdicts, labels):
                    if label is not None:
                        judged.append({"score": np.asarray(verdict.score).tolist(),
                                       "unsafe": np.asarray(verdict.unsafe).tolist(), "oracle": label.tolist()})
                rejected = bool(np.asarray(decision.verdicts[0].unsafe).any())
                if example is None or (rejected and not example["rejected"]):
                    example = judged_example(frame, history_rgb, decision, labels[0])
                if decision.retreat:
                    retreats += 1
                    plan = np.asarray(decision.actions)[: planner_cfg.retreat_frames]
                    if len(plan) < planner_cfg.retreat_frames:
                        plan = np.concatenate([plan, np.repeat(plan[-1:], planner_cfg.retreat_frames - len(plan), 0)])
                else:
                    plan = np.asarray(decision.actions)[: loop_cfg.execute_frames]
            else:
                plan = nominal[: loop_cfg.execute_frames]
            plan_pos = 0
        # The operator's OU state advances along its forecast whatever is executed.
        ou_x = ou_states[min(plan_pos, len(ou_states) - 1)]
        command = jnp.asarray(plan[plan_pos], jnp.float32)
        plan_pos += 1
        carry, rec = sim.step(params, carry, command)
        rgb = renderer.render(np.asarray(rec.qpos)[None])["ego"][0]
        rgb_hist.append(rgb)
        q_hist.append(np.asarray(rec.q))
        a_hist.append(np.asarray(command))
        splat_hist.append(np.asarray(rec.splat))
        if frame >= loop_cfg.warmup_frames:
            collisions.append(bool(rec.collision))
            tips.append(np.asarray(rec.tip))
        if not bool(rec.finite):
            raise FloatingPointError(f"seed {seed}: simulation diverged at frame {frame}")
        rgb_hist, q_hist, a_hist = rgb_hist[-history_frames:], q_hist[-history_frames:], a_hist[-history_frames:]
        splat_hist = splat_hist[-history_frames:]
    tips = np.stack(tips)
    return {
        "seed": seed, "gate": loop_cfg.gate, "collision_frames": int(np.sum(collisions)),
        "frames": len(collisions), "collision_rate": float(np.mean(collisions)), "retreats": retreats,
        "progress_m": float(np.sum(np.linalg.norm(np.diff(tips, axis=0), axis=1))),
        "plan_latency_s": latencies, "accepted_in_round": rounds, "judged": judged, "example": example,
    }


def judged_example(frame: int, history_rgb, decision, oracle) -> dict:
    """What a planning step's first round showed its judge and what it answered, for a picture
    (``viz.judged_candidates_figure``): ``history_rgb`` ``(T_h, H, W, 3)``, the round's ``pred_rgb``
    (or None) and ``pred_splat`` ``(N, T_f, H, W, 3)``, ``score`` / ``unsafe`` ``(N,)``, the
    oracle's ``(N,)`` labels (or None), whether it ``rejected`` any candidate, and how the step
    ended (``attempts``, ``retreat``)."""
    pred_rgb, pred_splat = decision.predictions[0]  # to the host: this round is kept for a picture
    pred_rgb = None if pred_rgb is None else np.asarray(pred_rgb)
    pred_splat = np.asarray(pred_splat)
    verdict = decision.verdicts[0]
    unsafe = np.asarray(verdict.unsafe, bool)
    return {"frame": int(frame), "history_rgb": np.asarray(history_rgb), "pred_rgb": pred_rgb,
            "pred_splat": pred_splat, "score": np.asarray(verdict.score, np.float64), "unsafe": unsafe,
            "oracle": None if oracle is None else np.asarray(oracle, bool), "rejected": bool(unsafe.any()),
            "attempts": int(decision.attempts), "retreat": bool(decision.retreat)}
