"""Per-contact world positions, forces, bodies and modes from an MJX state (jit-able).

MJX has no public ``mj_contactForce``: the force of a contact is read from ``efc_force`` at its
``efc_address`` (pyramidal cone: rows ``p = efc_force[adr : adr + 2(dim-1)]``, normal ``sum(p)``,
friction ``(p[2i] - p[2i+1]) * mu_i``; elliptic: ``[fn, ft1, ...]`` directly). This is the force in
the contact frame that ``mujoco.mj_contactForce`` returns on ``mjx.get_data`` of the same state;
the world-frame force is ``frame^T f_local`` (``frame`` rows: normal, tangent 1, tangent 2). By
MuJoCo's convention the normal points from geom 1 to geom 2 and the force is the one geom 1
exerts on geom 2.

A contact slot is active ("valid") when ``dist < includemargin``. The recorded contacts are the
``C`` slots of MJX (fixed by ``max_contact_points``), active first; C larger than the slot count
is zero-padded.

Contact mode (per active contact, from the relative velocity ``v_rel = v_2(p) - v_1(p)`` of the
two bodies at the contact point, ``v_b(p) = v_lin + w x (p - subtree_com[root(b)])`` from
``cvel``; ``v_n = v_rel . n`` with ``n`` the normal, ``v_t = |v_rel - v_n n|``):
``3`` separating if ``v_n > separating_speed`` (moving apart); else ``2`` sliding if
``v_t > slip_speed`` (the slip-speed threshold, 5 mm/s by default); else ``1`` sticking.
Inactive slots are ``0``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx


class ContactFrame(NamedTuple):
    """One frame's contacts, padded to C."""

    pos: jax.Array  # (C, 3) float32 world position
    force: jax.Array  # (C, 3) float32 world force on geom 2 (body 2) from geom 1
    valid: jax.Array  # (C,) bool
    mode: jax.Array  # (C,) int8
    bodies: jax.Array  # (C, 2) int32
    collision: jax.Array  # () bool: any active arm-object contact (all slots)


def contact_force_local(m: mjx.Model, d: mjx.Data) -> jax.Array:
    """``(ncon, 3)`` contact-frame forces (normal, tangent 1, tangent 2), as ``mj_contactForce``."""
    con = d._impl.contact
    ncon = con.dist.shape[0]
    if ncon == 0:
        return jnp.zeros((0, 3), jnp.float32)
    efc = d._impl.efc_force
    adr = np.asarray(con.efc_address)
    dim = np.asarray(con.dim)
    elliptic = int(m.opt.cone) == 1
    if np.any(adr < 0) or np.any(dim != dim[0]) or dim[0] == 1:
        raise ValueError(f"contact extraction expects condim 3/4/6 on every contact; dims {sorted(set(dim.tolist()))}")
    di = int(dim[0])
    if elliptic:
        rows = efc[adr[:, None] + np.arange(3)[None, :]]  # (ncon, 3): fn, ft1, ft2
        return rows.astype(jnp.float32)
    p = efc[adr[:, None] + np.arange(2 * (di - 1))[None, :]]  # (ncon, 2(dim-1))
    fn = jnp.sum(p, -1)
    ft1 = (p[:, 0] - p[:, 1]) * con.friction[:, 0]
    ft2 = (p[:, 2] - p[:, 3]) * con.friction[:, 1]
    return jnp.stack([fn, ft1, ft2], -1).astype(jnp.float32)


def _point_velocity(m: mjx.Model, d: mjx.Data, body: jax.Array, point: jax.Array) -> jax.Array:
    cvel = d.cvel[body]  # (..., 6): angular, linear at subtree_com of the root
    root = jnp.asarray(m.body_rootid)[body]
    r = point - d.subtree_com[root]
    return cvel[..., 3:] + jnp.cross(cvel[..., :3], r)


def extract_contacts(m: mjx.Model, d: mjx.Data, geom_is_arm: np.ndarray, geom_is_object: np.ndarray,
                     max_contacts: int, slip_speed: float, separating_speed: float) -> ContactFrame:
    """Contacts of ``d`` (after ``mjx.forward``/``mjx.step``), padded to ``max_contacts``.

    Args:
      geom_is_arm, geom_is_object: ``(ngeom,)`` bool masks (static numpy) for the collision flag.
    """
    con = d._impl.contact
    ncon = con.dist.shape[0]
    C = int(max_contacts)
    if ncon == 0:
        z3 = jnp.zeros((C, 3), jnp.float32)
        return ContactFrame(z3, z3, jnp.zeros(C, bool), jnp.zeros(C, jnp.int8),
                            jnp.zeros((C, 2), jnp.int32), jnp.zeros((), bool))
    valid = con.dist < con.includemargin
    frame = con.frame.reshape(ncon, 3, 3)
    f_world = jnp.einsum("ni,nij->nj", contact_force_local(m, d), frame)
    geom = con.geom.astype(jnp.int32)
    bodies = jnp.asarray(m.geom_bodyid)[geom]  # (ncon, 2)

    v1 = _point_velocity(m, d, bodies[:, 0], con.pos)
    v2 = _point_velocity(m, d, bodies[:, 1], con.pos)
    v_rel = v2 - v1
    normal = frame[:, 0]
    v_n = jnp.sum(v_rel * normal, -1)
    v_t = jnp.linalg.norm(v_rel - v_n[:, None] * normal, axis=-1)
    mode = jnp.where(v_n > separating_speed, 3, jnp.where(v_t > slip_speed, 2, 1))
    mode = jnp.where(valid, mode, 0).astype(jnp.int8)

    is_arm = jnp.asarray(geom_is_arm)[geom]
    is_obj = jnp.asarray(geom_is_object)[geom]
    arm_obj = (is_arm[:, 0] & is_obj[:, 1]) | (is_arm[:, 1] & is_obj[:, 0])
    collision = jnp.any(valid & arm_obj)

    # Active slots first (stable order), then take / pad to C.
    order = jnp.argsort(jnp.where(valid, 0, 1), stable=True)
    if C <= ncon:
        idx = order[:C]
        take = lambda x: x[idx]
        pad = 0
    else:
        take = lambda x: x[order]
        pad = C - ncon

    def fit(x, fill=0):
        x = take(x)
        if pad:
            x = jnp.concatenate([x, jnp.full((pad,) + x.shape[1:], fill, x.dtype)])
        return x

    valid_c = fit(valid, False)
    pos = jnp.where(valid_c[:, None], fit(con.pos.astype(jnp.float32)), 0.0)
    force = jnp.where(valid_c[:, None], fit(f_world), 0.0)
    bodies_c = jnp.where(valid_c[:, None], fit(bodies), 0)
    return ContactFrame(pos, force, valid_c, fit(mode), bodies_c.astype(jnp.int32), collision)
