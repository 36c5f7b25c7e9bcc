"""Pytrees passed between the simulation, the networks and the planners.

Shape letters: B batch, O object slots, H x W image (224 x 224), K push candidates.
Masks use one polarity everywhere: True = valid / active.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Obs:
    """Top-down orthographic observation (see ``geometry`` for the pixel convention).

    colour: [H, W, 3] uint8   colour heightmap (table is black, 0)
    depth:  [H, W]    float32 height above the table, metres
    seg:    [H, W]    int32   slot index + 1 of the object seen at each pixel, 0 = table
    """

    colour: jax.Array
    depth: jax.Array
    seg: jax.Array

    def object_masks(self, num_slots: int) -> jax.Array:
        """[..., O, H, W] bool: pixels of each slot."""
        ids = jnp.arange(1, num_slots + 1, dtype=self.seg.dtype)
        return self.seg[..., None, :, :] == ids.reshape((num_slots, 1, 1))


@struct.dataclass
class PushAction:
    """A straight push of the pusher's tip.

    start_xy_m: [2]  world (x, y) where the pusher is lowered
    angle_rad:  []   direction of travel, from +x towards +y
    length_m:   []   travel distance (VFT: 0.074 m; DIPN preset: 0.10 m)
    z_m:        []   height of the pusher's bottom above the table (default 0.01 m)
    """

    start_xy_m: jax.Array
    angle_rad: jax.Array
    length_m: jax.Array
    z_m: jax.Array

    @staticmethod
    def make(start_xy_m, angle_rad, length_m=0.074, z_m=0.01) -> PushAction:
        f = lambda v: jnp.asarray(v, jnp.float32)
        start = f(start_xy_m)
        shape = start.shape[:-1]
        return PushAction(
            start,
            jnp.broadcast_to(f(angle_rad), shape),
            jnp.broadcast_to(f(length_m), shape),
            jnp.broadcast_to(f(z_m), shape),
        )

    @property
    def direction(self) -> jax.Array:
        """[..., 2] unit vector of travel."""
        return jnp.stack([jnp.cos(self.angle_rad), jnp.sin(self.angle_rad)], -1)

    @property
    def end_xy_m(self) -> jax.Array:
        return self.start_xy_m + self.length_m[..., None] * self.direction


@struct.dataclass
class GraspAction:
    """A top-down parallel-jaw grasp.

    xy_m:      [2] world (x, y) of the grasp centre
    angle_rad: []  direction along which the jaws close, from +x towards +y. GN rotation
                   k in 0..15 is angle k * pi / 8; k and k + 8 are the same grasp.
    z_m:       []  height of the finger tips at the bottom of the descent
    """

    xy_m: jax.Array
    angle_rad: jax.Array
    z_m: jax.Array

    @staticmethod
    def make(xy_m, angle_rad, z_m) -> GraspAction:
        f = lambda v: jnp.asarray(v, jnp.float32)
        xy = f(xy_m)
        shape = xy.shape[:-1]
        return GraspAction(
            xy, jnp.broadcast_to(f(angle_rad), shape), jnp.broadcast_to(f(z_m), shape)
        )


def tree_where(pred: jax.Array, a, b):
    """Leaf-wise ``jnp.where(pred, a, b)`` of two pytrees of one structure (pred broadcasts)."""
    return jax.tree.map(lambda x, y: jnp.where(pred, x, y), a, b)
