"""Physics-oracle VFT: the MJX simulator as the search's transition model.

The planners see only observations, so the root ``SimState`` travels in the planner's ``params``:
``OracleParams(nets=<network params>, root=<SimState of the episode>)`` (vmap with in_axes
``OracleParams(None, 0)``). ``oracle_net_fns`` adapts ``NetFns`` to read ``params.nets``.

``make_sim_transition(world)(params, key, node, pushes[K])``: rebuild the node's state from the root
state + the node's planar deltas (x, y shifted, yaw turned about z, velocities zero), run the K
pushes in MJX (vmapped ``sim.push``, settle included), read the new planar poses and return them
as deltas from the root. Slow on CPU (MJX); meant for GPUs.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from mjx_clutter import geometry, sim
from mjx_clutter.primitives import PrimitiveConfig
from mjx_clutter.state import SimState
from mjx_clutter.types import PushAction
from mjx_clutter.world import World
from search.planners import NetFns, PoseDeltaState, net_fns_on


@struct.dataclass
class OracleParams:
    nets: Any
    root: SimState


def oracle_net_fns(nets: NetFns) -> NetFns:
    """``NetFns`` taking ``OracleParams`` (passes ``params.nets`` to the wrapped callables)."""
    return net_fns_on(nets, lambda p: p.nets)


def _quat_mul(a, b):
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                      aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def apply_deltas(root: SimState, delta: jax.Array) -> SimState:
    """root state with every active slot moved by delta [O, 3] (dx_m, dy_m, dyaw_rad), at rest."""
    q = root.slot_qpos()
    d = jnp.where(root.active[:, None], delta, 0.0)
    pos = q[:, :3].at[:, :2].add(d[:, :2])
    quat = _quat_mul(geometry.quat_from_yaw(d[:, 2]), q[:, 3:7])
    o = root.num_slots
    qpos = root.qpos.at[: 7 * o].set(jnp.concatenate([pos, quat], -1).reshape(-1))
    return root.replace(qpos=qpos, qvel=jnp.zeros_like(root.qvel))


def make_sim_transition(world: World, cfg: PrimitiveConfig = PrimitiveConfig()):
    """``sim_transition(params: OracleParams, key, node: PoseDeltaState, pushes [K]) -> [K] states``."""

    def sim_transition(params: OracleParams, key, node: PoseDeltaState, pushes: PushAction) -> PoseDeltaState:
        del key
        root = params.root
        start = apply_deltas(root, node.delta)
        k = pushes.angle_rad.shape[0]
        states = jax.tree.map(lambda x: jnp.broadcast_to(x, (k,) + x.shape), start)
        out = jax.vmap(lambda s, a: sim.push(world, cfg, s, a))(states, pushes)
        delta = out.poses() - root.poses()[None]
        delta = delta.at[..., 2].set(geometry.wrap_angle(delta[..., 2]))
        delta = jnp.where(root.active[None, :, None], delta, 0.0)
        return PoseDeltaState(delta, out.active)

    return sim_transition
