"""Batched episode recording: joystick -> IK -> MJX substeps -> contacts, camera and splat.

One frame (:func:`frame_step`, the "recording step"): the OU joystick updates the end-effector
target, damped-least-squares IK turns it into joint targets for the position actuators,
``substeps_per_frame`` ``mjx.step`` calls advance the physics, one ``mjx.forward`` makes every
derived quantity (contacts, constraint forces, camera pose, velocities) consistent with the
recorded ``qpos`` (both in one loop, :func:`physics_substeps`), and the frame's record is
extracted: arm state, action, target, contacts, collision flag, ego camera and its contact splat,
plus a finiteness check of the whole state.
``lax.scan`` runs the frames of a segment; ``vmap`` runs a batch of episodes. RGB images are
rendered afterwards from the recorded ``qpos`` with ``mujoco.Renderer``.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx
from mujoco.mjx._src import forward as mjx_forward  # the integrators mjx.step applies after forward
from mujoco.mjx._src.types import IntegratorType

from chronodreamer_jax import splat as splat_lib
from chronodreamer_jax.sim import scenes
from chronodreamer_jax.sim.config import SimConfig
from chronodreamer_jax.sim.contacts import extract_contacts
from chronodreamer_jax.sim.ik import solve_ik
from chronodreamer_jax.sim.joystick import OUParams, joystick_step

# Episode dict fields: name -> (shape after the leading T, dtype); "C" = cfg.max_contacts,
# "H" = image_size, "F" = number of friction coefficients.
N_FRICTION = 3
FIELDS = {
    "rgb_ego": (("H", "H", 3), np.uint8),
    "rgb_side": (("H", "H", 3), np.uint8),
    "contact_splat": (("H", "H", 3), np.uint8),
    "q": ((4,), np.float32),
    "qdot": ((4,), np.float32),
    "action": ((3,), np.float32),
    "ee_target": ((3,), np.float32),
    "contact_pos": (("C", 3), np.float32),
    "contact_force": (("C", 3), np.float32),
    "contact_valid": (("C",), np.bool_),
    "contact_mode": (("C",), np.int8),
    "contact_bodies": (("C", 2), np.int32),
    "collision": ((), np.bool_),
    "friction": ((N_FRICTION,), np.float32),
    "cam_pos": ((3,), np.float32),
    "cam_R_cw": ((3, 3), np.float32),
    "intrinsics": ((4,), np.float32),
}


def field_shapes(cfg: SimConfig) -> dict:
    """``{field: (shape_without_T, numpy dtype)}`` with C, H, F resolved for ``cfg``."""
    sub = {"H": cfg.image_size, "C": cfg.max_contacts}
    return {k: (tuple(sub.get(s, s) for s in shape), dt) for k, (shape, dt) in FIELDS.items()}


@dataclasses.dataclass(frozen=True)
class Scene:
    """A built scenario: its MuJoCo and MJX models and the indices the recorder needs."""

    spec: scenes.SceneSpec
    mj_model: mujoco.MjModel
    mjx_model: mjx.Model
    object_bodies: np.ndarray  # body ids of the free objects
    object_qadr: np.ndarray  # qpos address of each object's free joint
    geom_group: np.ndarray  # per geom: 0 table, 1 arm, 2 object (free or beam), -1 other
    ego_cam: int
    side_cam: int
    tip_site: int

    @property
    def geom_is_arm(self) -> np.ndarray:
        return self.geom_group == 1

    @property
    def geom_is_object(self) -> np.ndarray:
        return self.geom_group == 2


def _check_scenario(scenario: str) -> None:
    if scenario not in scenes.SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; known: {', '.join(scenes.SCENARIOS)}")


@functools.lru_cache(maxsize=None)
def make_scene(scenario: str, cfg: SimConfig) -> Scene:
    """Builds (cached) the scene of ``scenario`` with the physics settings of ``cfg``."""
    _check_scenario(scenario)
    spec = scenes.build_scene(
        scenario, max_contacts=cfg.max_contacts, timestep=cfg.timestep, solver=cfg.solver,
        iterations=cfg.iterations, ls_iterations=cfg.ls_iterations, cone=cfg.cone,
        integrator=cfg.integrator, image_size=cfg.image_size,
    )
    mj_model = mujoco.MjModel.from_xml_string(spec.xml)
    obj_bodies = np.array([mj_model.body(o.name).id for o in spec.objects], np.int32)
    obj_qadr = np.array([mj_model.jnt_qposadr[mj_model.body_jntadr[b]] for b in obj_bodies], np.int32)
    arm_bodies = {mj_model.body(f"link{i}").id for i in range(scenes.N_ARM_JOINTS)}
    obj_set = set(obj_bodies.tolist())
    beam_bodies = {i for i in range(mj_model.nbody) if mj_model.body(i).name.startswith("beam")}
    group = np.full(mj_model.ngeom, -1, np.int32)
    for g in range(mj_model.ngeom):
        b = int(mj_model.geom_bodyid[g])
        if mj_model.geom(g).name == "table":
            group[g] = 0
        elif b in arm_bodies and (mj_model.geom_contype[g] or mj_model.geom_conaffinity[g]):
            group[g] = 1
        elif (b in obj_set or b in beam_bodies) and (mj_model.geom_contype[g] or mj_model.geom_conaffinity[g]):
            group[g] = 2
    return Scene(
        spec=spec, mj_model=mj_model, mjx_model=mjx.put_model(mj_model), object_bodies=obj_bodies,
        object_qadr=obj_qadr, geom_group=group,
        ego_cam=mj_model.camera("ego").id, side_cam=mj_model.camera("side").id,
        tip_site=mj_model.site("tip").id,
    )


class EpisodeParams(NamedTuple):
    """Per-episode randomization (a pytree; batched over episodes)."""

    friction: jax.Array  # (3,) sliding friction of table, arm, objects
    mass_scale: jax.Array  # (n_objects,)
    workspace_lo: jax.Array  # (3,) the joystick box P
    workspace_hi: jax.Array  # (3,)
    ou_mu: jax.Array  # (3,) OU mean (cfg.ou_mu; an array so that it can be varied without a compile)


class FrameCarry(NamedTuple):
    d: mjx.Data
    ou_x: jax.Array  # (3,) raw OU state
    target: jax.Array  # (3,) end-effector target p
    q_target: jax.Array  # (4,) joint targets (IK warm start)


def ou_params(cfg: SimConfig, lo: jax.Array, hi: jax.Array, mu: jax.Array) -> OUParams:
    return OUParams(
        theta=cfg.ou_theta, mu=mu, sigma=cfg.ou_sigma,
        dt=cfg.control_dt, min_norm=cfg.ou_min_norm, deadzone=cfg.ou_deadzone,
        v_scale=cfg.ou_v_scale, lo=lo, hi=hi,
    )


def workspace_box(scene: Scene, cfg: SimConfig):
    """The joystick box P (fixed per scenario): the tray's interior less a margin, its xy
    half-extents scaled by ``cfg.workspace_xy_scale`` about the centre, within the arm's reach."""
    lo = np.asarray(scene.spec.workspace_lo, np.float32)
    hi = np.asarray(scene.spec.workspace_hi, np.float32)
    scale = np.array([cfg.workspace_xy_scale, cfg.workspace_xy_scale, 1.0], np.float32)
    c, h = 0.5 * (lo + hi), 0.5 * (hi - lo) * scale
    reach_lo, reach_hi = np.float32(scenes.REACH_LO), np.float32(scenes.REACH_HI)
    lo2 = np.clip(np.where(scale == 1, lo, c - h), reach_lo, reach_hi)
    hi2 = np.clip(np.where(scale == 1, hi, c + h), reach_lo, reach_hi)
    return jnp.asarray(lo2), jnp.asarray(hi2)


def episode_model(scene: Scene, params: EpisodeParams) -> mjx.Model:
    """The MJX model with the episode's friction and object masses (inertias scaled alike)."""
    m = scene.mjx_model
    group = jnp.asarray(scene.geom_group)
    mu = jnp.where(group == 0, params.friction[0], jnp.where(group == 1, params.friction[1], params.friction[2]))
    mu = jnp.where(group >= 0, mu, m.geom_friction[:, 0])
    friction = m.geom_friction.at[:, 0].set(mu)
    scale = jnp.ones(m.nbody, jnp.float32).at[scene.object_bodies].set(params.mass_scale)
    return m.replace(
        geom_friction=friction, body_mass=m.body_mass * scale,
        body_inertia=m.body_inertia * scale[:, None],
    )


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return jnp.stack([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])


def seed_key(seed: int) -> np.ndarray:
    """The raw threefry key (uint32[2]) of ``jax.random.PRNGKey(seed)`` for any 0 <= seed < 2**64."""
    seed = int(seed)
    if not 0 <= seed < 2**64:
        raise ValueError(f"seed must be in [0, 2**64), got {seed}")
    return np.array([seed >> 32, seed & 0xFFFFFFFF], np.uint32)


def init_episode(scene: Scene, cfg: SimConfig, key: jax.Array):
    """Randomizes an episode from ``key``: ``(params, carry, run_key)`` (no physics yet: the
    first ``cfg.settle_frames`` frames of the scan hold the start pose while objects settle)."""
    k_fric, k_mass, k_xy, k_yaw, k_run = jax.random.split(key, 5)
    n_obj = len(scene.spec.objects)
    lo_f, hi_f = cfg.friction_range
    lo_m, hi_m = cfg.mass_scale_range
    qpos = jnp.asarray(scene.mj_model.qpos0, jnp.float32)
    u_xy = jax.random.uniform(k_xy, (n_obj, 2))
    u_yaw = jax.random.uniform(k_yaw, (n_obj,), minval=-1.0, maxval=1.0)
    lying = jnp.array([float(v) for v in scenes.LYING_QUAT.split()], jnp.float32)
    for i, o in enumerate(scene.spec.objects):
        (x0, x1), (y0, y1) = o.region
        x = x0 + (x1 - x0) * u_xy[i, 0]
        y = y0 + (y1 - y0) * u_xy[i, 1]
        yaw = u_yaw[i] * min(o.max_yaw, cfg.yaw_range)
        q_yaw = jnp.stack([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
        quat = _quat_mul(q_yaw, lying) if o.lying else q_yaw
        a = int(scene.object_qadr[i])
        qpos = qpos.at[a : a + 7].set(jnp.concatenate([jnp.stack([x, y, jnp.float32(o.rest_height)]), quat]))
    lo, hi = workspace_box(scene, cfg)
    params = EpisodeParams(
        friction=jax.random.uniform(k_fric, (N_FRICTION,), jnp.float32, lo_f, hi_f),
        mass_scale=jax.random.uniform(k_mass, (n_obj,), jnp.float32, lo_m, hi_m),
        workspace_lo=lo, workspace_hi=hi, ou_mu=jnp.asarray(cfg.ou_mu, jnp.float32),
    )
    m = episode_model(scene, params)
    # Start with the tool above the middle of the box, the arm already there (IK from rest).
    target = jnp.concatenate([0.5 * (lo[:2] + hi[:2]), hi[2:]])
    q0, _ = solve_ik(target, jnp.asarray(scenes.Q_REST, jnp.float32), 40, cfg.ik_damping, cfg.ik_nullspace_gain)
    qpos = qpos.at[scenes.ARM_QPOS].set(q0)
    d = mjx.make_data(m).replace(qpos=qpos, ctrl=q0)
    carry = FrameCarry(d=d, ou_x=jnp.asarray(cfg.ou_mu, jnp.float32), target=target, q_target=q0)
    return params, carry, k_run


def ego_camera(scene: Scene, cfg: SimConfig, d: mjx.Data) -> splat_lib.Camera:
    """The ego camera of state ``d`` (pose and intrinsics at the dataset's image size)."""
    return splat_lib.camera_from_mujoco(
        d.cam_xpos[scene.ego_cam], d.cam_xmat[scene.ego_cam], float(scene.mj_model.cam_fovy[scene.ego_cam]),
        cfg.image_size, cfg.image_size,
    )


def ego_contact_splat(scene: Scene, cfg: SimConfig, d: mjx.Data, con, cam=None) -> jax.Array:
    """The (H, W, 3) uint8 contact splat of a frame's contacts ``con`` in the ego camera of ``d``
    (``cam``: that camera, when the caller has it already)."""
    cam = ego_camera(scene, cfg, d) if cam is None else cam
    image = splat_lib.render_contact_splat(con.pos, con.force, con.valid, cam, cfg.splat)
    return splat_lib.splat_to_uint8(image)


_INTEGRATORS = {IntegratorType.EULER: mjx_forward.euler, IntegratorType.IMPLICITFAST: mjx_forward.implicit}


def physics_substeps(m: mjx.Model, d: mjx.Data, substeps: int) -> mjx.Data:
    """``substeps`` ``mjx.step`` calls, then one ``mjx.forward``: the state after the substeps with
    every derived quantity (contacts, constraint forces, sites, velocities) consistent with it.

    Written as ``substeps + 1`` passes of one loop body (``forward``, then the integrator on all
    passes but the last) rather than a loop of ``mjx.step`` followed by ``mjx.forward``, so that
    the program holds one copy of ``forward`` instead of two: on the 2-core CPU that halves the
    recording step's XLA compile (flashlight-box 31.1 -> 15.9 s, HLO 2.6 -> 1.7 MB). The order
    of operations is mjx.step's; results agree with it to float rounding (XLA fuses the two
    programs differently), not bit for bit.
    """
    substeps = int(substeps)
    if substeps < 0:
        raise ValueError(f"substeps must be >= 0, got {substeps}")
    integrate = _INTEGRATORS.get(m.opt.integrator)
    if integrate is None:
        raise NotImplementedError(f"physics_substeps supports the Euler and implicitfast integrators, "
                                  f"not {m.opt.integrator!r}")

    def body(i, dd):
        dd = mjx.forward(m, dd)
        return jax.lax.cond(i < substeps, lambda x: integrate(m, x), lambda x: x, dd)

    return jax.lax.fori_loop(0, substeps + 1, body, d)


def frame_step(scene: Scene, cfg: SimConfig, m: mjx.Model, params: EpisodeParams, carry: FrameCarry,
               key: jax.Array, hold: jax.Array | bool = False):
    """The recording step of one frame: ``(carry, key) -> (carry, record)``.

    With ``hold`` (a settle frame) the joystick, target and joint targets stay as they are.

    ``record`` holds the per-frame fields of :data:`FIELDS` except RGB and friction, plus
    ``qpos`` (nq,) for rendering and ``finite`` () (the whole state finite after the frame).
    """
    ou = ou_params(cfg, params.workspace_lo, params.workspace_hi, params.ou_mu)
    x, command, target = joystick_step(key, carry.ou_x, carry.target, ou)
    q_target, _ = solve_ik(target, carry.q_target, cfg.ik_iterations, cfg.ik_damping, cfg.ik_nullspace_gain)
    x = jnp.where(hold, carry.ou_x, x)
    command = jnp.where(hold, 0.0, command)
    target = jnp.where(hold, carry.target, target)
    q_target = jnp.where(hold, carry.q_target, q_target)
    d = physics_substeps(m, carry.d.replace(ctrl=q_target), cfg.substeps_per_frame)
    con = extract_contacts(m, d, scene.geom_is_arm, scene.geom_is_object, cfg.max_contacts,
                           cfg.slip_speed, cfg.separating_speed)
    cam = ego_camera(scene, cfg, d)
    splat = ego_contact_splat(scene, cfg, d, con, cam)
    finite = (jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
              & jnp.all(jnp.isfinite(con.force)))
    record = {
        "contact_splat": splat,
        "q": d.qpos[scenes.ARM_QPOS].astype(jnp.float32),
        "qdot": d.qvel[scenes.ARM_QPOS].astype(jnp.float32),
        "action": command.astype(jnp.float32),
        "ee_target": target.astype(jnp.float32),
        "contact_pos": con.pos,
        "contact_force": con.force,
        "contact_valid": con.valid,
        "contact_mode": con.mode,
        "contact_bodies": con.bodies,
        "collision": con.collision,
        "cam_pos": cam.position.astype(jnp.float32),
        "cam_R_cw": cam.R_cw.astype(jnp.float32),
        "intrinsics": jnp.stack([cam.fx, cam.fy, cam.cx, cam.cy]).astype(jnp.float32),
        "qpos": d.qpos,
        "finite": finite,
    }
    return FrameCarry(d, x, target, q_target), record


def run_segment(scene: Scene, cfg: SimConfig, params: EpisodeParams, carry: FrameCarry,
                run_key: jax.Array, frame_ids: jax.Array):
    """``lax.scan`` of :func:`frame_step` over the frames ``frame_ids`` of one episode.

    Frame ids count simulated frames: ids ``< cfg.settle_frames`` are settle (hold) frames, and
    recorded frame ``t`` is id ``cfg.settle_frames + t``.
    """
    m = episode_model(scene, params)
    keys = jax.vmap(lambda i: jax.random.fold_in(run_key, i))(frame_ids)
    holds = frame_ids < cfg.settle_frames
    return jax.lax.scan(lambda c, kh: frame_step(scene, cfg, m, params, c, kh[0], kh[1]), carry, (keys, holds))


def sim_jit(cfg: SimConfig):
    """``jax.jit`` with the XLA backend optimization level of ``cfg.compile_opt_level`` (None:
    XLA's default), for every jit of the simulation: level 0 halves MJX's CPU compile times."""
    if cfg.compile_opt_level is None:
        return jax.jit
    return functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": int(cfg.compile_opt_level)})


@functools.lru_cache(maxsize=None)
def compiled_functions(scenario: str, cfg: SimConfig):
    """Jitted, vmapped ``(init(keys_B2), segment(params, carry, run_keys, frame_ids_K))`` (cached)."""
    scene = make_scene(scenario, cfg)
    jit = sim_jit(cfg)

    @jit
    def init(raw_keys):
        return jax.vmap(lambda k: init_episode(scene, cfg, jax.random.wrap_key_data(k, impl="threefry2x32")))(raw_keys)

    @jit
    def segment(params, carry, run_keys, frame_ids):
        return jax.vmap(lambda p, c, k: run_segment(scene, cfg, p, c, k, frame_ids))(params, carry, run_keys)

    return scene, init, segment


def segment_length(cfg: SimConfig) -> int:
    """Frames per ``segment`` call: the settle and recorded frames split into balanced segments of
    at most ``cfg.segment_frames`` (at most n_segments - 1 padding frames are simulated and dropped)."""
    total = cfg.settle_frames + cfg.frames_per_episode
    n_seg = -(-total // cfg.segment_frames)
    return -(-total // n_seg)


def precompile(scenario: str, cfg: SimConfig):
    """Compiles ``compiled_functions(scenario, cfg)``'s ``init`` and ``segment`` for a batch of
    ``cfg.batch_size`` without running them, and returns the two compiled executables.

    JAX keeps the executables in its compilation cache, so the first ``simulate_batch`` of the
    scenario then only traces. The data generator calls this for the scenarios still to come in
    background threads (XLA compiles with the GIL released): a recording step's compile (~40 s
    on a GPU at the paper config) then overlaps the simulation of the scenario before it."""
    _, init, segment = compiled_functions(scenario, cfg)
    raw = jax.ShapeDtypeStruct((cfg.batch_size, 2), jnp.uint32)
    params, carry, run_keys = jax.eval_shape(init, raw)
    frame_ids = jax.ShapeDtypeStruct((segment_length(cfg),), jnp.int32)
    return init.lower(raw).compile(), segment.lower(params, carry, run_keys, frame_ids).compile()


def derived_seed(seed: int, attempt: int) -> int:
    """The seed that replaces ``seed`` after ``attempt`` (>= 1) diverged draws."""
    return int(np.random.SeedSequence([int(seed), int(attempt), 0x5EED]).generate_state(2, np.uint32)
               .astype(np.uint64).dot(np.array([1 << 32, 1], np.uint64)) >> np.uint64(1))


def simulate_batch(scenario: str, cfg: SimConfig, seeds: Sequence[int], progress: Callable | None = None):
    """Simulates ``len(seeds) <= cfg.batch_size`` episodes together (padded to the batch size).

    Returns ``(records, friction, finite)``: ``records`` a dict of numpy arrays ``(n, T, ...)``
    (including ``qpos``), ``friction`` ``(n, 3)``, ``finite`` ``(n,)`` bool (every frame finite).
    """
    n = len(seeds)
    if not 1 <= n <= cfg.batch_size:
        raise ValueError(f"need 1..{cfg.batch_size} seeds per batch, got {n}")
    scene, init, segment = compiled_functions(scenario, cfg)
    padded = list(seeds) + [seeds[0]] * (cfg.batch_size - n)
    raw = jnp.asarray(np.stack([seed_key(s) for s in padded]))
    params, carry, run_keys = init(raw)
    T, S = cfg.frames_per_episode, cfg.settle_frames
    total = S + T
    seg = segment_length(cfg)
    chunks = []
    for start in range(0, total, seg):
        carry, rec = segment(params, carry, run_keys, jnp.arange(start, start + seg, dtype=jnp.int32))
        rec = jax.tree.map(lambda x: np.asarray(x[:n]), rec)
        chunks.append(rec)
        if progress is not None:
            done = min(start + seg, total) - max(start, S)
            if done > 0:
                progress(n * done)
    records = {k: np.concatenate([c[k] for c in chunks], axis=1)[:, S:total] for k in chunks[0]}
    finite = np.concatenate([c["finite"] for c in chunks], axis=1)[:, :total].all(axis=1)
    del records["finite"]
    return records, np.asarray(params.friction[:n]), finite
