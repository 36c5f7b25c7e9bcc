"""Contact detection for the clutter world: MJX's collision driver with a tighter broad phase.

MJX's JAX backend runs each collision function (one per geom-type pair and mesh) on a static
list of candidate geom pairs, every step. Its only broad phase, the ``max_geom_pairs`` numeric,
keeps the k pairs whose bounding spheres are closest, with one k for every group. In this world
the box-mesh groups (24 pairs each in the vft-10 pool) cost most, and bounding spheres of
blocks overlap long before the blocks do.

Here each group gets its own k (:func:`group_caps`): at most ``neighbours`` partners per geom,
so a group of n1 x n2 geoms keeps ``min(n1, n2) * neighbours`` pairs (``n (n - 1) / 2`` pairs of
one set: ``n * neighbours / 2``). Pairs are ranked by the separation of their oriented bounding
boxes (the separating-axis test on 15 axes), which is tight for these blocks: a pair left out is
one whose boxes are farther apart than those of every pair kept. Everything after the broad
phase (the collision functions, the cap on contact points, the constraint rows) is MJX's own.

:func:`step` is ``mjx.step`` with this broad phase; with ``caps=None`` it is ``mjx.step``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_clutter._mjx import collision_driver as cd
from mjx_clutter._mjx import constraint, forward, mjx, smooth, solver

Caps = dict  # collision_driver.FunctionKey -> int: pairs evaluated per group


def group_caps(model: mujoco.MjModel, neighbours: int) -> Caps:
    """Pairs to evaluate per collision group of ``model`` (see the module docstring)."""
    caps = {}
    for key, pairs in cd._geom_groups(model).items():
        if set(key.types) & cd._GEOM_NO_BROADPHASE:
            continue
        g = np.asarray(pairs)[:, :2]
        if key.types[0] == key.types[1] and key.data_ids[0] == key.data_ids[1]:  # pairs within one set
            cap = math.ceil(len(set(g.ravel())) * neighbours / 2)
        else:
            cap = min(len(set(g[:, 0])), len(set(g[:, 1]))) * neighbours
        caps[key] = int(min(cap, len(pairs)))
    return caps


def obb_separation(pos1, mat1, half1, pos2, mat2, half2) -> jax.Array:
    """Signed distance (m) between two oriented boxes along their best separating axis.

    ``pos`` [3] centres, ``mat`` [3, 3] rotations (columns = box axes), ``half`` [3] half sizes.
    Positive: separated by at least that much; negative: the boxes overlap.
    """
    axes = jnp.concatenate([mat1.T, mat2.T, jnp.cross(mat1.T[:, None, :], mat2.T[None, :, :]).reshape(9, 3)])
    norm = jnp.linalg.norm(axes, axis=-1, keepdims=True)
    valid = norm[:, 0] > 1e-6
    axes = axes / jnp.where(valid[:, None], norm, 1.0)
    r1 = jnp.abs(axes @ mat1) @ half1
    r2 = jnp.abs(axes @ mat2) @ half2
    gap = jnp.abs(axes @ (pos2 - pos1)) - r1 - r2
    return jnp.max(jnp.where(valid, gap, -jnp.inf))


def _obb_gaps(m, d, geom) -> jax.Array:
    """[P] OBB separations of the geom pairs ``geom`` [P, 2]."""
    aabb = m.geom_aabb[geom]  # [P, 2, 6]: centre offset (geom frame), half sizes
    mat = d.geom_xmat[geom]  # [P, 2, 3, 3]
    centre = d.geom_xpos[geom] + jnp.einsum("pgij,pgj->pgi", mat, aabb[..., :3])
    return jax.vmap(obb_separation)(centre[:, 0], mat[:, 0], aabb[:, 0, 3:], centre[:, 1], mat[:, 1], aabb[:, 1, 3:])


def collision(m, d, caps: Caps):
    """``collision_driver.collision`` with per-group caps and OBB ranking (one unbatched Data)."""
    if d._impl.ncon == 0:
        return d
    groups = cd._contact_groups(m, d)
    for key, contact in groups.items():
        cap = caps.get(key)
        if cap is not None and contact.geom.shape[0] > cap:
            _, idx = jax.lax.top_k(-_obb_gaps(m, d, contact.geom), k=cap)
            contact = jax.tree_util.tree_map(lambda x, idx=idx: x[idx], contact)
        func = cd._COLLISION_FUNC[key.types]
        dist, pos, frame = func(m, d, key, contact.geom)
        if func.ncon > 1:
            contact = jax.tree_util.tree_map(lambda x, r=func.ncon: jnp.repeat(x, r, axis=0), contact)
        groups[key] = contact.replace(dist=dist, pos=pos, frame=frame)

    by_condim = {}
    for key, contact in groups.items():
        by_condim.setdefault(key.condim, []).append(contact)
    sizes = {c: int(np.sum(d._impl.contact.dim == c)) for c in by_condim}  # the slots make_data made
    merged = []
    for condim in sorted(by_condim):
        contact = jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *by_condim[condim])
        n, size = contact.geom.shape[0], sizes[condim]
        if n > size:  # more candidates than make_data made slots for: keep the most penetrating
            _, idx = jax.lax.top_k(-contact.dist, k=size)
            contact = jax.tree_util.tree_map(lambda x, idx=idx: x[idx], contact)
        elif n < size:  # fewer candidates than MJX sized for: pad with contacts far apart (inactive)
            pad = jnp.zeros(size - n, jnp.int32)
            contact = jax.tree_util.tree_map(lambda x: jnp.concatenate([x, x[pad]]), contact)
            contact = contact.replace(dist=contact.dist.at[n:].set(1e10))
        merged.append(contact)
    contact = jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *merged)
    return d.tree_replace({"_impl.contact": contact.replace(dim=d._impl.contact.dim,
                                                            efc_address=d._impl.contact.efc_address)})


def step(m, d, caps: Caps | None = None):
    """One physics step: ``mjx.step`` (Euler, no sensors, no tendons) with :func:`collision`."""
    if caps is None:
        return mjx.step(m, d)
    d = smooth.kinematics(m, d)
    d = smooth.com_pos(m, d)
    d = smooth.camlight(m, d)
    d = smooth.tendon(m, d)
    d = smooth.crb(m, d)
    d = smooth.tendon_armature(m, d)
    d = smooth.factor_m(m, d)
    d = collision(m, d, caps)
    d = constraint.make_constraint(m, d)
    d = smooth.transmission(m, d)
    d = forward.fwd_velocity(m, d)
    d = forward.fwd_actuation(m, d)
    d = forward.fwd_acceleration(m, d)
    d = solver.solve(m, d) if d._impl.efc_J.size else d.replace(qacc=d.qacc_smooth)
    return forward.euler(m, d)
