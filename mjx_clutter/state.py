"""Scene and simulation-state pytrees, and the conversions between them.

A :class:`Scene` says what is on the table (which slots, where, what colour, which is the
target). A :class:`SimState` is what the physics carries between primitives: joint positions and
velocities only (no ``mjx.Data``: it is rebuilt inside each primitive), so states are small and
can be stored, batched and moved between the MJX and C backends freely.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjx_clutter import geometry
from mjx_clutter.world import FINGER_OPEN_M, GRIPPER_PARK, PUSHER_PARK, World


@struct.dataclass
class Scene:
    """What is on the table.

    pos_m:  [O, 3] body centre (x, y, z) in the world frame
    quat:   [O, 4] orientation (w, x, y, z)
    active: [O]    bool, True = on the table
    colour: [O, 3] uint8 RGB
    target: []     int32 slot of the retrieval target, -1 = none
    """

    pos_m: jax.Array
    quat: jax.Array
    active: jax.Array
    colour: jax.Array
    target: jax.Array


@struct.dataclass
class SimState:
    """Physics state between primitives.

    qpos:   [7 O + 9]  free joints of the slots, then the tools (see ``world``)
    qvel:   [6 O + 9]
    active: [O] bool   slots on the table (the others are parked)
    colour: [O, 3] uint8
    target: [] int32   retrieval target slot, -1 = none
    ok:     [] bool    False once the physics went bad (NaN, blow-up, object through the table);
                       a bad sample keeps its last good qpos/qvel and stays flagged.
    """

    qpos: jax.Array
    qvel: jax.Array
    active: jax.Array
    colour: jax.Array
    target: jax.Array
    ok: jax.Array

    @property
    def num_slots(self) -> int:
        return self.active.shape[-1]

    def slot_qpos(self) -> jax.Array:
        """[..., O, 7] (x, y, z, qw, qx, qy, qz) per slot."""
        o = self.num_slots
        return self.qpos[..., : 7 * o].reshape(self.qpos.shape[:-1] + (o, 7))

    def slot_qvel(self) -> jax.Array:
        """[..., O, 6] (vx, vy, vz, wx, wy, wz) per slot."""
        o = self.num_slots
        return self.qvel[..., : 6 * o].reshape(self.qvel.shape[:-1] + (o, 6))

    def poses(self) -> jax.Array:
        """[..., O, 3] planar poses (x_m, y_m, yaw_rad)."""
        q = self.slot_qpos()
        return jnp.concatenate([q[..., :2], geometry.yaw_from_quat(q[..., 3:7])[..., None]], -1)


def scene_to_state(world: World, scene: Scene) -> SimState:
    """Place a scene's objects (parking inactive slots) at rest. Jittable; vmap over scenes."""
    park = jnp.asarray(world.park_pos)
    pos = jnp.where(scene.active[:, None], scene.pos_m, park)
    unit = jnp.array([1.0, 0.0, 0.0, 0.0])
    quat = jnp.where(scene.active[:, None], scene.quat, unit)
    quat = quat / jnp.linalg.norm(quat, axis=-1, keepdims=True)
    slots = jnp.concatenate([pos, quat], -1).reshape(-1)
    tools = jnp.array(PUSHER_PARK + GRIPPER_PARK + (0.0, FINGER_OPEN_M, FINGER_OPEN_M))
    qpos = jnp.concatenate([slots, tools]).astype(jnp.float32)
    qvel = jnp.zeros(world.push_model.nv, jnp.float32)
    return SimState(
        qpos=qpos,
        qvel=qvel,
        active=jnp.asarray(scene.active, bool),
        colour=jnp.asarray(scene.colour, jnp.uint8),
        target=jnp.asarray(scene.target, jnp.int32),
        ok=jnp.asarray(True),
    )


def state_to_scene(state: SimState) -> Scene:
    q = state.slot_qpos()
    return Scene(q[..., :3], q[..., 3:7], state.active, state.colour, state.target)


def empty_scene(world: World) -> Scene:
    o = world.num_slots
    return Scene(
        pos_m=jnp.asarray(world.park_pos),
        quat=jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0]), (o, 1)),
        active=jnp.zeros(o, bool),
        colour=jnp.zeros((o, 3), jnp.uint8),
        target=jnp.asarray(-1, jnp.int32),
    )


def stack(trees):
    """Stack a list of pytrees along a new leading axis."""
    return jax.tree.map(lambda *x: jnp.stack(x), *trees)


def to_numpy(tree):
    return jax.tree.map(np.asarray, tree)
