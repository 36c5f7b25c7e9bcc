"""DIPN's canonical push frame: the scene rotated and shifted so that every push looks the same.

In the frame the push travels along +row and starts at pixel ``origin_px`` (VFT: (40, 112) in a
224 x 224 window), so the network's action input is the constant ``[r0, c0, r0 + L, c0]``.
The frame is a rigid map of image pixels (``mjx_clutter.geometry``: row <-> x, col <-> y, so
a world angle rotates (row, col) exactly as it rotates (x, y))::

    to_frame(p)   = R(-theta) (p - s) + o        p: image pixel, s: push start (image pixels)
    from_frame(q) = R(+theta) (q - o) + s        o: origin_px, theta: push angle (+x towards +y)

Displacements rotate with R(+theta) back to the image / world; rotations (yaw deltas) are the
same in both frames.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from mjx_clutter import geometry
from mjx_clutter.types import PushAction
from nets import image_ops


@struct.dataclass
class PushFrame:
    """A push's frame transform (all pixel units; arrays may carry leading batch dims).

    angle_rad: []  push direction in the world/image (from +x/+row towards +y/+col)
    start_px:  [2] push start, continuous image (row, col)
    origin_px: [2] where the start lands in the frame
    length_px: []  push length
    """

    angle_rad: jax.Array
    start_px: jax.Array
    origin_px: jax.Array
    length_px: jax.Array

    def to_frame(self, points_px: jax.Array) -> jax.Array:
        """[..., 2] image (row, col) -> frame (row, col)."""
        s, o = image_ops.bcast_last(self.start_px, points_px), image_ops.bcast_last(self.origin_px, points_px)
        return image_ops.rotate_points(points_px - s, -self.angle_rad) + o

    def from_frame(self, points_px: jax.Array) -> jax.Array:
        """[..., 2] frame (row, col) -> image (row, col)."""
        s, o = image_ops.bcast_last(self.start_px, points_px), image_ops.bcast_last(self.origin_px, points_px)
        return image_ops.rotate_points(points_px - o, self.angle_rad) + s

    def vector_to_frame(self, d_px: jax.Array) -> jax.Array:
        return image_ops.rotate_points(d_px, -self.angle_rad)

    def vector_from_frame(self, d_px: jax.Array) -> jax.Array:
        return image_ops.rotate_points(d_px, self.angle_rad)

    def warp(self, img: jax.Array, size: int, method: image_ops.Method = "nearest") -> jax.Array:
        """Image [H, W, *C] seen in a ``size x size`` frame window (zeros outside the image)."""
        return image_ops.sample(img, self.from_frame(image_ops.pixel_grid(size, size)), method)

    def action_vector(self) -> jax.Array:
        """[4] the network's action input (r0, c0, r0 + L, c0), frame pixels."""
        r0, c0 = self.origin_px[0], self.origin_px[1]
        return jnp.stack([r0, c0, r0 + self.length_px, c0]).astype(jnp.float32)


def make_push_frame(push: PushAction, origin_px: tuple[int, int] = (40, 112)) -> PushFrame:
    """The frame of one (unbatched) ``PushAction``; vmap for many."""
    start = geometry.world_to_pixel(jnp.asarray(push.start_xy_m, jnp.float32))
    return PushFrame(
        angle_rad=jnp.asarray(push.angle_rad, jnp.float32),
        start_px=start,
        origin_px=jnp.asarray(origin_px, jnp.float32),
        length_px=jnp.asarray(push.length_m, jnp.float32) / geometry.PIXEL_SIZE_M,
    )


def frame_to_world_deltas(frame: PushFrame, deltas_frame: jax.Array) -> jax.Array:
    """[..., 3] (dx_px, dy_px, dtheta_deg) in the frame -> [..., 3] (dx_m, dy_m, dyaw_rad) world."""
    d_img = frame.vector_from_frame(deltas_frame[..., :2])
    return jnp.concatenate([d_img * geometry.PIXEL_SIZE_M, jnp.deg2rad(deltas_frame[..., 2:3])], -1)


def world_to_frame_deltas(frame: PushFrame, deltas_world: jax.Array) -> jax.Array:
    """[..., 3] (dx_m, dy_m, dyaw_rad) world -> [..., 3] (dx_px, dy_px, dtheta_deg), yaw wrapped."""
    d_frame = frame.vector_to_frame(deltas_world[..., :2] / geometry.PIXEL_SIZE_M)
    dyaw = geometry.wrap_angle(deltas_world[..., 2:3])
    return jnp.concatenate([d_frame, jnp.rad2deg(dyaw)], -1)
