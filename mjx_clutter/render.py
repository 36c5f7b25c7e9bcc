"""Top-down orthographic observations by exact ray / convex-piece intersection, in jax.numpy.

Every pixel casts a vertical ray down from above the table; every convex piece of every active
slot is a set of half-spaces {p : n . p <= d}; the ray's entry point into a piece is the largest
entering-face parameter if it is not beyond the smallest exiting one. The highest entry wins.
That is exact for any pose (tilted or toppled objects too), needs no meshes, and is jittable and
vmappable. Pieces are visited by a ``lax.scan`` so memory stays at one [H*W, F] slab per image.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from mjx_clutter import geometry
from mjx_clutter import objects as objlib
from mjx_clutter.state import SimState
from mjx_clutter.types import Obs
from mjx_clutter.world import World

_RAY_TOP_M = 1.0


@functools.cache
def pool_pieces(world: World):
    """(piece_slot [P] int32, planes [P, F, 4] float32 in body frames), padded to the max F."""
    slots, planes = [], []
    for s, name in enumerate(world.slot_names):
        for piece in objlib.get(name).pieces:
            slots.append(s)
            planes.append(piece.halfplanes())
    f = max(len(p) for p in planes)
    pad = np.zeros((len(planes), f, 4), np.float32)
    pad[..., 3] = 1.0  # 0 . p <= 1: always true
    for i, p in enumerate(planes):
        pad[i, : len(p)] = p
    return np.asarray(slots, np.int32), pad


def _quat_to_mat(q):
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def render_poses(world: World, pos_m, quat, active, colour, image_size: int = geometry.IMAGE_SIZE,
                 pixel_size_m: float = geometry.PIXEL_SIZE_M) -> Obs:
    """Observation of slots at poses.

    pos_m [O, 3], quat [O, 4] (w, x, y, z), active [O] bool, colour [O, 3] uint8.
    ``image_size`` x ``pixel_size_m`` should cover the 0.448 m workspace (tests use coarser grids).
    """
    piece_slot, planes = pool_pieces(world)
    pos_m, quat, active = jnp.asarray(pos_m, jnp.float32), jnp.asarray(quat, jnp.float32), jnp.asarray(active, bool)
    idx = jnp.arange(image_size, dtype=jnp.float32)
    px = geometry.X_MIN + (idx + 0.5) * pixel_size_m
    py = geometry.Y_MIN + (idx + 0.5) * pixel_size_m
    xx, yy = jnp.meshgrid(px, py, indexing="ij")
    ray_xy = jnp.stack([xx.reshape(-1), yy.reshape(-1)], -1)  # [HW, 2]
    rot = _quat_to_mat(quat)  # [O, 3, 3]

    def piece(carry, inp):
        depth, seg = carry
        slot, hp = inp
        n_w = hp[:, :3] @ rot[slot].T  # [F, 3] world normals
        d_w = hp[:, 3] + n_w @ pos_m[slot]
        num = d_w[None, :] - (ray_xy @ n_w[:, :2].T + n_w[None, :, 2] * _RAY_TOP_M)  # [HW, F]
        den = -n_w[None, :, 2]  # [1, F]: n . (0, 0, -1)
        ratio = num / jnp.where(jnp.abs(den) < 1e-9, 1.0, den)
        entering, exiting = den < -1e-9, den > 1e-9
        t_in = jnp.max(jnp.where(entering, ratio, -jnp.inf), axis=-1)
        t_out = jnp.min(jnp.where(exiting, ratio, jnp.inf), axis=-1)
        parallel_ok = jnp.all(jnp.where(~entering & ~exiting, num >= 0, True), axis=-1)
        hit = (t_in <= t_out) & parallel_ok & active[slot] & jnp.isfinite(t_in)
        z = jnp.maximum(_RAY_TOP_M - t_in, 0.0)
        closer = hit & (z > depth)
        return (jnp.where(closer, z, depth), jnp.where(closer, slot + 1, seg)), None

    init = (jnp.zeros(ray_xy.shape[0], jnp.float32), jnp.zeros(ray_xy.shape[0], jnp.int32))
    (depth, seg), _ = jax.lax.scan(piece, init, (jnp.asarray(piece_slot), jnp.asarray(planes)))
    shape = (image_size, image_size)
    depth, seg = depth.reshape(shape), seg.reshape(shape)
    palette = jnp.concatenate([jnp.zeros((1, 3), jnp.uint8), jnp.asarray(colour, jnp.uint8)])
    return Obs(colour=palette[seg], depth=depth, seg=seg)


def observe(world: World, state: SimState, image_size: int = geometry.IMAGE_SIZE,
            pixel_size_m: float = geometry.PIXEL_SIZE_M) -> Obs:
    """The observation of a simulation state. Jittable; ``jax.vmap`` over states."""
    q = state.slot_qpos()
    return render_poses(world, q[:, :3], q[:, 3:7], state.active, state.colour, image_size, pixel_size_m)


def render_planar(world: World, poses, active, colour, **kw) -> Obs:
    """Observation of objects resting flat at planar poses [O, 3] (x_m, y_m, yaw_rad)."""
    z = jnp.asarray(world.half_height_m)
    pos = jnp.concatenate([poses[:, :2], z[:, None]], -1)
    return render_poses(world, pos, geometry.quat_from_yaw(poses[:, 2]), active, colour, **kw)
