"""MJX backend: push, grasp and settle as pure, jittable, vmappable functions.

Each function takes the static ``world`` and ``cfg`` first (mark them static in ``jax.jit``) and
one unbatched :class:`SimState`; batch with ``jax.vmap``. :func:`batched` returns cached,
jitted, vmapped versions. The C backend in ``mjx_clutter.sim_cpu`` has the same signatures.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from mjx_clutter import collision
from mjx_clutter import primitives as prim
from mjx_clutter._mjx import mjx
from mjx_clutter.primitives import PrimitiveConfig
from mjx_clutter.state import SimState
from mjx_clutter.types import GraspAction, PushAction
from mjx_clutter.world import World


class _Model:
    """An MJX model and its broad-phase caps (static), stepped by :meth:`step`."""

    def __init__(self, world: World, variant: str):
        self.mjx = world.mjx_model(variant)
        self.caps = world.pair_caps(variant)

    def step(self, d, ctrl):
        return collision.step(self.mjx, d.replace(ctrl=ctrl), self.caps)


def _data(world: World, variant: str, state: SimState):
    m = _Model(world, variant)
    d = mjx.make_data(m.mjx)
    return m, d.replace(
        qpos=state.qpos, qvel=state.qvel, qfrc_applied=prim.antigravity(world, state.active)
    )


def _settle(world: World, cfg: PrimitiveConfig, m, d, active):
    """Idle until every active object is slower than ``cfg.settle_speed_m_s`` (or the cap)."""
    qpos, qvel = prim.tools_at(world, d.qpos, d.qvel)
    d = d.replace(qpos=qpos, qvel=qvel)
    idle = prim.idle_schedule(world)
    chunk = cfg.settle_chunk_steps
    n_chunks = max(1, cfg.settle_max_steps // chunk)

    def body(carry):
        i, d = carry
        d = jax.lax.fori_loop(0, chunk, lambda _, d: m.step(d, idle), d)
        return i + 1, d

    def cond(carry):
        i, d = carry
        moving = prim.max_active_speed(world, d.qvel, active) > cfg.settle_speed_m_s
        return (i < n_chunks) & (moving | (i == 0))

    chunks, d = jax.lax.while_loop(cond, body, (jnp.asarray(0), d))
    return d, chunks * chunk


def _finish(world: World, cfg: PrimitiveConfig, before: SimState, qpos, qvel, active) -> SimState:
    ok = before.ok & prim.physics_ok(world, cfg, qpos, qvel, active)
    keep = lambda new, old: jnp.where(ok, new, old)
    return before.replace(
        qpos=keep(qpos, before.qpos), qvel=keep(qvel, before.qvel), active=active, ok=ok
    )


def settle(world: World, cfg: PrimitiveConfig, state: SimState) -> SimState:
    """Let the scene come to rest with both tools parked."""
    m, d = _data(world, "push", state)
    d, _ = _settle(world, cfg, m, d, state.active)
    return _finish(world, cfg, state, d.qpos, d.qvel, state.active)


def push(world: World, cfg: PrimitiveConfig, state: SimState, action: PushAction) -> SimState:
    """Execute one straight push, then settle. Lengths beyond ``cfg.max_push_length_m`` are cut."""
    return push_counted(world, cfg, state, action)[0]


def push_counted(world: World, cfg: PrimitiveConfig, state: SimState, action: PushAction):
    """:func:`push` that also returns the number of physics steps it took."""
    qpos, qvel = prim.push_start(world, cfg, state.qpos, state.qvel, action)
    m, d = _data(world, "push", state.replace(qpos=qpos, qvel=qvel))
    n = cfg.push_steps(world.physics.timestep_s)
    d = jax.lax.fori_loop(0, n, lambda t, d: m.step(d, prim.push_schedule(world, cfg, action, t)), d)
    d, settle_steps = _settle(world, cfg, m, d, state.active)
    return _finish(world, cfg, state, d.qpos, d.qvel, state.active), n + settle_steps


def grasp(world: World, cfg: PrimitiveConfig, state: SimState, action: GraspAction):
    """Execute one grasp. Returns (state, success [] bool, slot [] int32 or -1).

    On success the grasped slot is removed from the scene (parked, ``active`` False); the rest
    then settles with the gripper gone.
    """
    o = world.num_slots
    qpos0, qvel0 = prim.grasp_start(world, cfg, state.qpos, state.qvel, action)
    m, d = _data(world, "grasp", state.replace(qpos=qpos0, qvel=qvel0))
    z_before = state.slot_qpos()[:, 2]
    d = jax.lax.fori_loop(
        0, cfg.grasp_steps(), lambda t, d: m.step(d, prim.grasp_schedule(world, cfg, action, t)), d
    )
    ok_lift = prim.physics_ok(world, cfg, d.qpos, d.qvel, state.active)
    success, slot = prim.grasp_result(world, cfg, d.qpos[: 7 * o].reshape(o, 7)[:, 2], state.active, z_before)
    success = success & ok_lift
    slot = jnp.where(success, slot, -1)
    qpos, qvel, active = remove_slot(world, d.qpos, d.qvel, state.active, slot)
    m2, d2 = _data(world, "push", state.replace(qpos=qpos, qvel=qvel, active=active))
    d2, _ = _settle(world, cfg, m2, d2, active)
    new = _finish(world, cfg, state, d2.qpos, d2.qvel, active)
    return new, success & new.ok, jnp.where(new.ok, slot, -1)


def remove_slot(world: World, qpos, qvel, active, slot):
    """Park ``slot`` (no-op for -1): teleport it to its park pose, zero its velocity."""
    o = world.num_slots
    hit = (jnp.arange(o) == slot) & (slot >= 0)
    q = qpos[: 7 * o].reshape(o, 7)
    park = jnp.concatenate([jnp.asarray(world.park_pos), jnp.tile(jnp.array([1.0, 0, 0, 0]), (o, 1))], -1)
    q = jnp.where(hit[:, None], park, q)
    v = qvel[: 6 * o].reshape(o, 6)
    v = jnp.where(hit[:, None], 0.0, v)
    return (
        qpos.at[: 7 * o].set(q.reshape(-1)),
        qvel.at[: 6 * o].set(v.reshape(-1)),
        active & ~hit,
    )


@functools.cache
def batched(world: World, cfg: PrimitiveConfig = PrimitiveConfig()):
    """Jitted, vmapped ``(push, grasp, settle)`` over a leading batch axis, cached per config."""
    p = jax.jit(jax.vmap(functools.partial(push, world, cfg)))
    g = jax.jit(jax.vmap(functools.partial(grasp, world, cfg)))
    s = jax.jit(jax.vmap(functools.partial(settle, world, cfg)))
    return p, g, s
