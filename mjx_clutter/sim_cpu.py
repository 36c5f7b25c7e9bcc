"""C backend: the same primitives through MuJoCo's C engine (``mujoco.rollout``, all cores).

Signatures mirror ``mjx_clutter.sim`` but take and return *batched* numpy pytrees (leading
axis B), since the C engine's speed comes from running many rollouts across threads. The
control schedules are the very functions the MJX backend scans over, evaluated for every step
into arrays, so both engines see the same inputs. Settling runs in chunks and stops each sample
where the MJX backend's loop would.
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout

from mjx_clutter import primitives as prim
from mjx_clutter.primitives import PrimitiveConfig
from mjx_clutter.state import SimState
from mjx_clutter.types import GraspAction, PushAction
from mjx_clutter.world import World

_CONTROL_SPEC = mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_QFRC_APPLIED
_STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS


class CpuBackend:
    """Thread pool + per-thread ``MjData`` for one world. ``nthread`` defaults to all cores."""

    def __init__(self, world: World, cfg: PrimitiveConfig = PrimitiveConfig(), nthread: int | None = None):
        self.world = world
        self.cfg = cfg
        self.nthread = nthread or os.cpu_count() or 1
        self._pool = rollout.Rollout(nthread=self.nthread)
        self.last_settle_steps = np.zeros(0, np.int64)
        self._datas = {
            v: [mujoco.MjData(world.model(v)) for _ in range(self.nthread)] for v in ("push", "grasp")
        }

    def close(self):
        self._pool.close()

    # -- state <-> C arrays ------------------------------------------------------------------
    def _initial_state(self, variant: str, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        m = self.world.model(variant)
        d = self._datas[variant][0]
        size = mujoco.mj_stateSize(m, _STATE_SPEC)
        out = np.empty((qpos.shape[0], size))
        for b in range(qpos.shape[0]):
            mujoco.mj_resetData(m, d)
            d.qpos[:] = qpos[b]
            d.qvel[:] = qvel[b]
            mujoco.mj_getState(m, d, out[b], _STATE_SPEC)
        return out

    def _split_state(self, variant: str, states: np.ndarray):
        m = self.world.model(variant)
        nq, nv = m.nq, m.nv
        return states[:, 1 : 1 + nq], states[:, 1 + nq : 1 + nq + nv]  # [time, qpos, qvel, ...]

    def _controls(self, ctrl: np.ndarray, active: np.ndarray) -> np.ndarray:
        """ctrl [B, steps, 9] -> [B, steps, ncontrol] in mujoco's order: ctrl, qfrc_applied."""
        frc = np.asarray(_antigravity(self.world, jnp.asarray(active)))
        frc = np.broadcast_to(frc[:, None], ctrl.shape[:2] + frc.shape[-1:])
        return np.concatenate([np.asarray(ctrl, np.float64), frc], -1)

    def _run(self, variant: str, qpos, qvel, controls):
        init = self._initial_state(variant, qpos, qvel)
        states, _ = self._pool.rollout(
            self.world.model(variant), self._datas[variant], init, controls, control_spec=_CONTROL_SPEC
        )
        qpos, qvel = self._split_state(variant, states[:, -1])
        # MuJoCo resets a diverging simulation (and its clock) to the model's defaults: mark it NaN
        # so the caller's physics check flags the sample.
        t_end = init[:, 0] + controls.shape[1] * self.world.physics.timestep_s
        reset = np.abs(states[:, -1, 0] - t_end) > 0.5 * self.world.physics.timestep_s
        qpos[reset] = np.nan
        return qpos, qvel

    def _settle(self, qpos, qvel, active):
        """Idle in chunks of ``settle_chunk_steps``; a sample stops after the first chunk that ends
        with every active object slower than ``settle_speed_m_s`` (at most ``settle_max_steps``):
        what the MJX backend's ``while_loop`` does for each sample of a batch."""
        qpos, qvel = (np.array(x, np.float64)
                      for x in _tools_parked(self.world, jnp.asarray(qpos), jnp.asarray(qvel)))
        active = np.asarray(active)
        idle = np.asarray(prim.idle_schedule(self.world))
        chunk = self.cfg.settle_chunk_steps
        moving = np.ones(qpos.shape[0], bool)
        steps = np.zeros(qpos.shape[0], np.int64)
        for _ in range(max(1, self.cfg.settle_max_steps // chunk)):
            idx = np.flatnonzero(moving)
            if idx.size == 0:
                break
            ctrl = np.broadcast_to(idle, (idx.size, chunk, idle.shape[0]))
            qpos[idx], qvel[idx] = self._run("push", qpos[idx], qvel[idx], self._controls(ctrl, active[idx]))
            steps[idx] += chunk
            moving[idx] = _max_active_speed(self.world, qvel[idx], active[idx]) > self.cfg.settle_speed_m_s
        self.last_settle_steps = steps  # [B] of the latest settle, for the benchmarks' step counts
        return qpos, qvel

    def _finish(self, before: SimState, qpos, qvel, active) -> SimState:
        ok = np.asarray(before.ok) & _physics_ok(self.world, self.cfg, qpos, qvel, active)
        keep = lambda new, old: np.where(ok[:, None], new, old).astype(np.float32)
        return before.replace(
            qpos=keep(qpos, before.qpos), qvel=keep(qvel, before.qvel), active=np.asarray(active), ok=ok
        )

    # -- primitives (batched) ------------------------------------------------------------------
    def settle(self, state: SimState) -> SimState:
        state = jax.tree.map(np.asarray, state)
        qpos, qvel = self._settle(state.qpos, state.qvel, state.active)
        return self._finish(state, qpos, qvel, state.active)

    def push(self, state: SimState, action: PushAction) -> SimState:
        state = jax.tree.map(np.asarray, state)
        qpos, qvel, ctrl = _push_plan(self.world, self.cfg, jax.tree.map(jnp.asarray, state),
                                      jax.tree.map(jnp.asarray, action))
        qpos, qvel = self._run("push", np.asarray(qpos, np.float64), np.asarray(qvel, np.float64),
                               self._controls(np.asarray(ctrl), state.active))
        qpos, qvel = self._settle(qpos, qvel, state.active)
        return self._finish(state, qpos, qvel, state.active)

    def grasp(self, state: SimState, action: GraspAction):
        """Batched grasp: (state, success [B] bool, slot [B] int32)."""
        state = jax.tree.map(np.asarray, state)
        w, o = self.world, self.world.num_slots
        qpos0, qvel0, ctrl = _grasp_plan(w, self.cfg, jax.tree.map(jnp.asarray, state),
                                         jax.tree.map(jnp.asarray, action))
        qpos, qvel = self._run("grasp", np.asarray(qpos0, np.float64), np.asarray(qvel0, np.float64),
                               self._controls(np.asarray(ctrl), state.active))
        z_before = state.qpos[:, : 7 * o].reshape(-1, o, 7)[:, :, 2]
        success, slot = _grasp_result(w, self.cfg, qpos[:, : 7 * o].reshape(-1, o, 7)[:, :, 2], state.active, z_before)
        lift_ok = _physics_ok(w, self.cfg, qpos, qvel, state.active)
        success = np.asarray(success) & lift_ok
        slot = np.where(success, np.asarray(slot), -1)
        qpos, qvel, active = _remove_slot(w, qpos, qvel, state.active, slot)
        qpos, qvel, active = np.array(qpos, np.float64), np.array(qvel, np.float64), np.asarray(active)
        qpos, qvel = self._settle(qpos, qvel, active)
        new = self._finish(state, qpos, qvel, active)
        return new, success & new.ok, np.where(new.ok, slot, -1).astype(np.int32)


# Jitted helpers that evaluate the shared schedules for a whole batch at once.
@functools.partial(jax.jit, static_argnums=0)
def _antigravity(world: World, active):
    return jax.vmap(lambda a: prim.antigravity(world, a))(active)


def _max_active_speed(world: World, qvel: np.ndarray, active: np.ndarray) -> np.ndarray:
    """[B] the fastest active object's linear speed, m/s (``primitives.max_active_speed`` in numpy: the
    settle calls it on fewer samples every chunk, and a jitted one would compile for each size); NaN
    where the physics failed (which ``moving`` then reads as at rest: nothing more to settle)."""
    o = world.num_slots
    v = np.linalg.norm(qvel[:, : 6 * o].reshape(-1, o, 6)[:, :, :3], axis=-1)
    return np.where(active, v, 0.0).max(-1)


@functools.partial(jax.jit, static_argnums=0)
def _tools_parked(world: World, qpos, qvel):
    return jax.vmap(lambda q, v: prim.tools_at(world, q, v))(qpos, qvel)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _push_plan(world: World, cfg: PrimitiveConfig, state: SimState, action: PushAction):
    t = jnp.arange(cfg.push_steps(world.physics.timestep_s))

    def one(qpos, qvel, a):
        qpos, qvel = prim.push_start(world, cfg, qpos, qvel, a)
        return qpos, qvel, jax.vmap(lambda t: prim.push_schedule(world, cfg, a, t))(t)

    return jax.vmap(one)(state.qpos, state.qvel, action)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _grasp_plan(world: World, cfg: PrimitiveConfig, state: SimState, action: GraspAction):
    t = jnp.arange(cfg.grasp_steps())

    def one(qpos, qvel, a):
        qpos, qvel = prim.grasp_start(world, cfg, qpos, qvel, a)
        return qpos, qvel, jax.vmap(lambda t: prim.grasp_schedule(world, cfg, a, t))(t)

    return jax.vmap(one)(state.qpos, state.qvel, action)


def _physics_ok(world: World, cfg: PrimitiveConfig, qpos, qvel, active) -> np.ndarray:
    return np.asarray(_physics_ok_jit(world, cfg, qpos.astype(np.float32), qvel.astype(np.float32), active))


@functools.partial(jax.jit, static_argnums=(0, 1))
def _physics_ok_jit(world, cfg, qpos, qvel, active):
    return jax.vmap(lambda q, v, a: prim.physics_ok(world, cfg, q, v, a))(qpos, qvel, active)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _grasp_result(world, cfg, z, active, z_before):
    return jax.vmap(lambda z, a, z0: prim.grasp_result(world, cfg, z, a, z0))(z, active, z_before)


@functools.partial(jax.jit, static_argnums=0)
def _remove_slot(world, qpos, qvel, active, slot):
    from mjx_clutter.sim import remove_slot

    return jax.vmap(functools.partial(remove_slot, world))(qpos, qvel, active, slot)
