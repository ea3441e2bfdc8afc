"""The four DreamerBench scenes as MJCF built in code (MJX's JAX backend).

Every scene holds a yellow table plane, a 4-joint capsule arm on a pedestal with a tool at its tip
(site ``tip``), an ego camera on the forearm (``ego``) and a fixed side camera (``side``), plus the
scenario's objects:

* ``flashlight-box``: the tool is a flashlight (capsule); one free box on the table.
* ``flashlight-coca``: flashlight tool; one standing coca-cola can (16-sided convex mesh,
  32 vertices) that slides, tips and rolls.
* ``waterbottle-coca``: probe tool; a water bottle lying on its side (convex mesh of 4 rings,
  64 vertices: rolls) and a standing coca can.
* ``fea-flashlight``: probe tool; four vertical cantilever beams and two standing flashlights
  (16-sided convex meshes). MJX's JAX backend has no flex (deformables), so each beam is a chain of
  ``BEAM_LINKS`` capsule links joined by ball joints with stiffness and damping: a lumped
  (Euler-Bernoulli-like) bending beam. Limits: no axial or shear compliance, no torsion mode of
  its own (the ball joint's stiffness acts on all three rotation axes alike), bending lumped at the
  joints, beams do not collide with each other or with the table.

MJX restrictions this respects (see docs/sim.md): no cylinder/ellipsoid vs box/mesh pairs (cans,
bottles and flashlights are convex meshes <= 64 vertices or capsules), zero margins on mesh pairs,
and a fixed number of contact slots capped with the ``max_contact_points`` custom numeric.

Collision bits (contype/conaffinity; a pair collides if ``ct1 & ca2 or ct2 & ca1``):
table 1, arm 2, objects 4, beams 8, tray rim 16. Arm links: contype 2, conaffinity 4|8 (objects
and beams; no arm self-contacts, no arm-table, no arm-rim); the tool: conaffinity 1|4|8 (it also
touches the table); objects: contype 4, conaffinity 1|2|4|8|16; beams: contype 8, conaffinity
2|4; the rim (4 static boxes, 3 cm high, around the objects' area): contype 16, conaffinity 4.
The rim keeps pushed objects inside the joystick box P (the tray's interior less 2 cm) over
300-600-frame episodes (with P centred on the objects' start and no rim the contact fraction fell
from ~35% over 64 frames to ~15% over 400).

Layout: world x points away from the arm's base (at the origin) across the table, z up; the
table top is z = 0. The qpos layout is always: 4 arm joints first (``ARM_QPOS``), then the free
joints of the objects in body order (7 each) and, for ``fea-flashlight``, the beams' ball joints.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np

SCENARIOS = ("flashlight-box", "flashlight-coca", "waterbottle-coca", "fea-flashlight")

N_ARM_JOINTS = 4
ARM_QPOS = slice(0, N_ARM_JOINTS)
BEAM_LINKS = 4

# Arm geometry (metres).
PEDESTAL_HEIGHT = 0.12
SHOULDER_OFFSET = 0.05
UPPER_ARM = 0.22
FOREARM = 0.20
TOOL_LENGTH = 0.12
TOOL_RADIUS = 0.016
ARM_RADIUS = 0.022
# Arm rest configuration (rad): tool pointing down in front of the objects.
Q_REST = (0.0, -0.7, 1.2, 1.07)
JOINT_RANGE = ((-2.6, 2.6), (-1.5, 1.6), (-0.2, 2.6), (-1.6, 2.2))

CAN_RADIUS, CAN_HALF_HEIGHT = 0.033, 0.06
FLASHLIGHT_RADIUS, FLASHLIGHT_HALF_HEIGHT = 0.02, 0.075
BOX_HALF = (0.04, 0.035, 0.035)
BOTTLE_RADIUS, BOTTLE_HALF_LENGTH = 0.032, 0.1
BEAM_RADIUS, BEAM_LINK_LENGTH = 0.011, 0.05

# Orientation of a lying object: its mesh axis (z) turned onto world x (90 deg about y).
LYING_QUAT = "0.7071068 0 0.7071068 0"

# Absolute bounds of any joystick target (m): inside the arm's comfortable reach.
REACH_LO = (0.22, -0.26, 0.015)
REACH_HI = (0.56, 0.26, 0.22)

EGO_FOVY = 75.0
# Ego camera above the wrist, looking along the forearm and this much below it (deg).
EGO_TILT_DEG = 40.0
SIDE_FOVY = 50.0


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """A free object: its body name, how it rests and where it is dropped.

    Attributes:
      name: body (and geom) name.
      rest_height: z of the body origin when resting upright (m).
      lying: the mesh axis is laid horizontally (a bottle on its side) before the yaw.
      region: ((x_lo, x_hi), (y_lo, y_hi)) of the initial position (uniform).
      mass: nominal mass (kg); randomized per episode by a factor in cfg.mass_scale_range.
      max_yaw: the initial yaw is uniform in +-min(max_yaw, cfg.yaw_range) (rad).
    """

    name: str
    rest_height: float
    lying: bool
    region: tuple
    mass: float
    max_yaw: float = math.pi


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    """What the simulator needs to know about a built scene besides its MJCF."""

    scenario: str
    xml: str
    objects: tuple  # of ObjectSpec, in body (qpos) order
    workspace_lo: tuple  # the joystick target box P (m, world): the tray's interior less
    workspace_hi: tuple  # WORKSPACE_MARGIN in x, y; z from the scenario
    tray: tuple  # ((x0, x1), (y0, y1)) inner faces of the tray rim
    n_beams: int


def _fmt(values: Sequence[float]) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def cylinder_vertices(radius: float, half_height: float, sides: int = 16) -> np.ndarray:
    """A convex prism approximating a cylinder along z: ``(2*sides, 3)`` vertices."""
    ang = 2 * np.pi * np.arange(sides) / sides
    ring = np.stack([radius * np.cos(ang), radius * np.sin(ang)], -1)
    return np.concatenate(
        [np.concatenate([ring, np.full((sides, 1), z)], -1) for z in (-half_height, half_height)]
    )


def bottle_vertices(radius: float, half_length: float, sides: int = 16) -> np.ndarray:
    """A bottle along z as 4 rings (body and neck): ``(4*sides, 3)`` = 64 vertices, convex."""
    ang = 2 * np.pi * np.arange(sides) / sides
    rings = [
        (radius, -half_length),
        (radius, 0.45 * half_length),
        (0.45 * radius, 0.8 * half_length),
        (0.45 * radius, half_length),
    ]
    out = []
    for r, z in rings:
        out.append(np.stack([r * np.cos(ang), r * np.sin(ang), np.full(sides, z)], -1))
    return np.concatenate(out)


def _look_at_xyaxes(pos, target) -> str:
    """MuJoCo ``xyaxes`` of a camera at ``pos`` looking at ``target`` with world z up."""
    pos, target = np.asarray(pos, float), np.asarray(target, float)
    fwd = target - pos
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    return _fmt(np.concatenate([right, up]))


def _arm_xml(tool_rgba: str, ego_camera: bool = True) -> str:
    """The arm: pedestal (world), yaw, shoulder, elbow and wrist hinges; the tool on the wrist."""
    s = math.sin(math.radians(EGO_TILT_DEG))
    c = math.cos(math.radians(EGO_TILT_DEG))
    cam = (
        f'<camera name="ego" pos="{FOREARM:.4f} 0 {ARM_RADIUS + 0.045:.4f}" xyaxes="0 -1 0 {s:.5f} 0 {c:.5f}" '
        f'fovy="{EGO_FOVY}"/>'
        if ego_camera
        else ""
    )
    r = JOINT_RANGE
    return f"""
    <geom name="pedestal" type="capsule" fromto="0 0 0 0 0 {PEDESTAL_HEIGHT - 0.03}" size="0.04"
          contype="0" conaffinity="0" rgba="0.3 0.3 0.35 1"/>
    <body name="link0" pos="0 0 {PEDESTAL_HEIGHT}" gravcomp="1">
      <joint name="j0" type="hinge" axis="0 0 1" range="{r[0][0]} {r[0][1]}" damping="1.0" armature="0.02"/>
      <geom name="shoulder" type="capsule" fromto="0 0 0 0 0 {SHOULDER_OFFSET}" size="0.03"
            contype="0" conaffinity="0" rgba="0.35 0.35 0.4 1"/>
      <body name="link1" pos="0 0 {SHOULDER_OFFSET}" gravcomp="1">
        <joint name="j1" type="hinge" axis="0 1 0" range="{r[1][0]} {r[1][1]}" damping="1.0" armature="0.02"/>
        <geom name="upper_arm" type="capsule" fromto="0 0 0 {UPPER_ARM} 0 0" size="{ARM_RADIUS}"
              contype="2" conaffinity="12" rgba="0.75 0.75 0.8 1"/>
        <body name="link2" pos="{UPPER_ARM} 0 0" gravcomp="1">
          <joint name="j2" type="hinge" axis="0 1 0" range="{r[2][0]} {r[2][1]}" damping="0.8" armature="0.01"/>
          <geom name="forearm" type="capsule" fromto="0 0 0 {FOREARM} 0 0" size="{ARM_RADIUS * 0.85:.4f}"
                contype="2" conaffinity="12" rgba="0.75 0.75 0.8 1"/>
          {cam}
          <body name="link3" pos="{FOREARM} 0 0" gravcomp="1">
            <joint name="j3" type="hinge" axis="0 1 0" range="{r[3][0]} {r[3][1]}" damping="0.5" armature="0.01"/>
            <geom name="tool" type="capsule" fromto="0 0 0 {TOOL_LENGTH} 0 0" size="{TOOL_RADIUS}"
                  contype="2" conaffinity="13" mass="0.15" rgba="{tool_rgba}"/>
            <site name="tip" pos="{TOOL_LENGTH + TOOL_RADIUS} 0 0" size="0.006" rgba="1 0 0 1"/>
          </body>
        </body>
      </body>
    </body>"""


def _actuators_xml() -> str:
    gains = (60.0, 60.0, 40.0, 20.0)
    kv = (4.0, 4.0, 2.5, 1.2)
    lines = []
    for i, (kp, d) in enumerate(zip(gains, kv)):
        lo, hi = JOINT_RANGE[i]
        lines.append(
            f'<position name="a{i}" joint="j{i}" kp="{kp}" kv="{d}" ctrlrange="{lo} {hi}" ctrllimited="true"/>'
        )
    return "<actuator>" + "".join(lines) + "</actuator>"


def arm_only_xml() -> str:
    """The arm alone (same kinematics as in every scene): the model the IK solver runs on."""
    return f"""<mujoco model="arm">
  <compiler angle="radian"/>
  <worldbody>{_arm_xml("0.2 0.2 0.2 1", ego_camera=False)}
  </worldbody>
</mujoco>"""


def _free_body(spec: ObjectSpec, mesh: str | None, geom_extra: str, rgba: str) -> str:
    quat = LYING_QUAT if spec.lying else "1 0 0 0"
    if mesh is not None:
        geom = f'<geom name="{spec.name}" type="mesh" mesh="{mesh}" rgba="{rgba}" {geom_extra}/>'
    else:
        geom = f'<geom name="{spec.name}" rgba="{rgba}" {geom_extra}/>'
    cx = 0.5 * sum(spec.region[0])
    cy = 0.5 * sum(spec.region[1])
    return f"""
    <body name="{spec.name}" pos="{cx:.4f} {cy:.4f} {spec.rest_height:.4f}" quat="{quat}">
      <freejoint name="{spec.name}_free"/>
      {geom.replace('/>', f' mass="{spec.mass}" contype="4" conaffinity="31" condim="3"/>')}
    </body>"""


# The tray: a low rim on the table around the objects' area (inner faces, m), so that pushed
# objects stay within the arm's reach over long (300-600 frame) episodes.
TRAY_WALL = (0.01, 0.015)  # half thickness, half height
# The joystick box P is the tray's interior shrunk by this much in x and y (m).
WORKSPACE_MARGIN = 0.02


def _tray_xml(tray) -> str:
    (x0, x1), (y0, y1) = tray
    t, h = TRAY_WALL
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    hx, hy = 0.5 * (x1 - x0) + 2 * t, 0.5 * (y1 - y0)
    walls = [
        ("tray_near", (x0 - t, cy, h), (t, hy, h)),
        ("tray_far", (x1 + t, cy, h), (t, hy, h)),
        ("tray_right", (cx, y0 - t, h), (hx, t, h)),
        ("tray_left", (cx, y1 + t, h), (hx, t, h)),
    ]
    return "".join(
        f'<geom name="{n}" type="box" pos="{_fmt(p)}" size="{_fmt(sz)}" contype="16" conaffinity="4" '
        f'condim="3" rgba="0.8 0.5 0.15 1"/>'
        for n, p, sz in walls
    )


def _beam_xml(name: str, x: float, y: float, stiffness: float, damping: float) -> str:
    inner = ""
    for i in reversed(range(BEAM_LINKS)):
        pos = "0 0 0" if i == 0 else f"0 0 {BEAM_LINK_LENGTH}"
        joint = (
            f'<joint name="{name}_j{i}" type="ball" stiffness="{stiffness}" damping="{damping}" armature="0.0005"/>'
        )
        inner = f"""
      <body name="{name}_l{i}" pos="{pos}">
        {joint}
        <geom name="{name}_g{i}" type="capsule" fromto="0 0 {BEAM_RADIUS} 0 0 {BEAM_LINK_LENGTH}"
              size="{BEAM_RADIUS}" density="1100" contype="8" conaffinity="6" rgba="0.2 0.55 0.9 1"/>
        {inner}
      </body>"""
    return f"""
    <body name="{name}" pos="{x:.4f} {y:.4f} 0.0">
      <geom name="{name}_foot" type="cylinder" size="0.02 0.004" contype="0" conaffinity="0"
            rgba="0.15 0.15 0.2 1"/>{inner}
    </body>"""


def build_scene(scenario: str, *, max_contacts: int, timestep: float, solver: str = "Newton",
                iterations: int = 10, ls_iterations: int = 10, cone: str = "pyramidal",
                integrator: str = "implicitfast", image_size: int = 64) -> SceneSpec:
    """Builds a scenario's MJCF.

    Args:
      scenario: one of :data:`SCENARIOS`.
      max_contacts: cap on MJX contact slots (``max_contact_points``) and the padded C.
      timestep, solver, iterations, ls_iterations, cone, integrator: MuJoCo options.
      image_size: offscreen framebuffer size (square) the renderer may use.

    Raises:
      ValueError: unknown scenario or option.
    """
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; known: {', '.join(SCENARIOS)}")
    if solver not in ("Newton", "CG"):
        raise ValueError(f"solver must be 'Newton' or 'CG' (MJX), got {solver!r}")
    if cone not in ("pyramidal", "elliptic"):
        raise ValueError(f"cone must be 'pyramidal' or 'elliptic', got {cone!r}")
    if integrator not in ("Euler", "implicitfast"):
        raise ValueError(f"integrator must be 'Euler' or 'implicitfast', got {integrator!r}")
    if max_contacts < 1:
        raise ValueError(f"max_contacts must be >= 1, got {max_contacts}")

    assets = [
        f'<mesh name="can" vertex="{_fmt(cylinder_vertices(CAN_RADIUS, CAN_HALF_HEIGHT).ravel())}"/>',
        f'<mesh name="flashlight" vertex="{_fmt(cylinder_vertices(FLASHLIGHT_RADIUS, FLASHLIGHT_HALF_HEIGHT).ravel())}"/>',
        f'<mesh name="bottle" vertex="{_fmt(bottle_vertices(BOTTLE_RADIUS, BOTTLE_HALF_LENGTH).ravel())}"/>',
    ]
    flashlight_rgba = "0.15 0.15 0.17 1"
    probe_rgba = "0.85 0.3 0.2 1"
    bodies: list[str] = []
    objects: list[ObjectSpec] = []
    n_beams = 0
    eps = 0.002
    if scenario == "flashlight-box":
        tool = flashlight_rgba
        o = ObjectSpec("box", BOX_HALF[2] + eps, False, ((0.37, 0.43), (-0.04, 0.04)), 0.25)
        objects.append(o)
        bodies.append(_free_body(o, None, f'type="box" size="{_fmt(BOX_HALF)}"', "0.7 0.45 0.25 1"))
        tray, z_range = ((0.29, 0.51), (-0.11, 0.11)), (0.02, 0.10)
    elif scenario == "flashlight-coca":
        tool = flashlight_rgba
        o = ObjectSpec("can", CAN_HALF_HEIGHT + eps, False, ((0.36, 0.44), (-0.06, 0.06)), 0.35)
        objects.append(o)
        bodies.append(_free_body(o, "can", "", "0.8 0.05 0.05 1"))
        # A smaller tray than the box's: a tipped can rolls, and contact got rarer (18% of 400 frames).
        tray, z_range = ((0.305, 0.495), (-0.095, 0.095)), (0.02, 0.15)
    elif scenario == "waterbottle-coca":
        tool = probe_rgba
        b = ObjectSpec("bottle", BOTTLE_RADIUS + eps, True, ((0.40, 0.42), (-0.09, -0.05)), 0.3, math.pi / 12)
        c = ObjectSpec("can", CAN_HALF_HEIGHT + eps, False, ((0.36, 0.44), (0.05, 0.09)), 0.35)
        objects += [b, c]
        bodies.append(_free_body(b, "bottle", "", "0.55 0.75 0.95 0.9"))
        bodies.append(_free_body(c, "can", "", "0.8 0.05 0.05 1"))
        tray, z_range = ((0.28, 0.54), (-0.13, 0.13)), (0.02, 0.15)
    else:  # fea-flashlight
        tool = probe_rgba
        f1 = ObjectSpec("flashlight_a", FLASHLIGHT_HALF_HEIGHT + eps, False, ((0.35, 0.41), (-0.06, -0.03)), 0.15)
        f2 = ObjectSpec("flashlight_b", FLASHLIGHT_HALF_HEIGHT + eps, False, ((0.35, 0.41), (0.03, 0.06)), 0.15)
        objects += [f1, f2]
        bodies.append(_free_body(f1, "flashlight", "", flashlight_rgba))
        bodies.append(_free_body(f2, "flashlight", "", "0.25 0.25 0.3 1"))
        n_beams = 4
        for i, (x, y) in enumerate([(0.32, -0.11), (0.32, 0.11), (0.46, -0.11), (0.46, 0.11)]):
            bodies.append(_beam_xml(f"beam{i}", x, y, stiffness=1.2, damping=0.02))
        tray, z_range = ((0.27, 0.51), (-0.15, 0.15)), (0.03, 0.19)

    side_pos, side_target = (0.32, -0.9, 0.45), (0.32, 0.0, 0.06)
    xml = f"""<mujoco model="{scenario}">
  <compiler angle="radian"/>
  <option timestep="{timestep}" solver="{solver}" iterations="{iterations}" ls_iterations="{ls_iterations}"
          cone="{cone}" integrator="{integrator}"/>
  <size memory="8M"/>
  <custom>
    <numeric name="max_contact_points" data="{int(max_contacts)}"/>
  </custom>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="{max(int(image_size), 64)}" offheight="{max(int(image_size), 64)}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.6 0.6 0.6" specular="0 0 0"/>
  </visual>
  <asset>
    <material name="table" rgba="0.95 0.82 0.2 1" reflectance="0" specular="0" shininess="0"/>
    {''.join(assets)}
  </asset>
  <worldbody>
    <geom name="table" type="plane" size="1.0 1.0 0.05" material="table" contype="1" conaffinity="4" condim="3"/>
    <camera name="side" pos="{_fmt(side_pos)}" xyaxes="{_look_at_xyaxes(side_pos, side_target)}" fovy="{SIDE_FOVY}"/>
    {_tray_xml(tray)}
    {_arm_xml(tool)}
    {''.join(bodies)}
  </worldbody>
  {_actuators_xml()}
</mujoco>"""
    (x0, x1), (y0, y1) = tray
    m = WORKSPACE_MARGIN
    lo, hi = (x0 + m, y0 + m, z_range[0]), (x1 - m, y1 - m, z_range[1])
    return SceneSpec(scenario, xml, tuple(objects), lo, hi, tray, n_beams)
