"""Top-down orthographic observations by exact ray / convex-piece intersection, in jax.numpy.

Every pixel casts a vertical ray down from above the table; every convex piece of every active
slot is a set of half-spaces {p : n . p <= d}; the ray's entry point into a piece is the largest
entering-face parameter if it is not beyond the smallest exiting one. The highest entry wins.
That is exact for any pose (tilted or toppled objects too), needs no meshes, and is jittable and
vmappable. Pieces are visited by a ``lax.scan``; each casts only the rays of a square window that
holds its footprint in any pose (:func:`piece_window_px`), so memory stays at one [w, w, F] slab.
"""

from __future__ import annotations

import functools
import math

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


@functools.cache
def pool_piece_bounds(world: World):
    """(centre [P, 3] float32 in body frames, radius_m [P] float32): a ball around every convex piece
    (the order of :func:`pool_pieces`)."""
    centres, radii = [], []
    for name in world.slot_names:
        for piece in objlib.get(name).pieces:
            v = np.asarray(piece.vertices(), np.float64)
            c = v.mean(0)
            centres.append(c)
            radii.append(np.linalg.norm(v - c, axis=1).max())
    return np.asarray(centres, np.float32), np.asarray(radii, np.float32)


def piece_window_px(world: World, pixel_size_m: float = geometry.PIXEL_SIZE_M) -> int:
    """Side of the square pixel window that holds any piece of the pool's footprint, in any pose."""
    r_px = float(np.max(pool_piece_bounds(world)[1])) / pixel_size_m
    return 2 * int(math.ceil(r_px)) + 4


def _piece_hits(hp, rot, pos, xs, ys):
    """Ray entry of one convex piece: half-planes hp [F, 4] (body frame) at rotation rot [3, 3] and
    position pos [3]; pixel-centre coordinates xs [H], ys [W] (m). -> (hit [H, W] bool, z [H, W] m)."""
    n_w = hp[:, :3] @ rot.T  # [F, 3] world normals
    d_w = hp[:, 3] + n_w @ pos
    num = d_w - (xs[:, None, None] * n_w[:, 0] + ys[None, :, None] * n_w[:, 1] + n_w[:, 2] * _RAY_TOP_M)
    den = -n_w[:, 2]  # [F]: n . (0, 0, -1)
    ratio = num / jnp.where(jnp.abs(den) < 1e-9, 1.0, den)  # [H, W, F]
    entering, exiting = den < -1e-9, den > 1e-9
    t_in = jnp.max(jnp.where(entering, ratio, -jnp.inf), axis=-1)
    t_out = jnp.min(jnp.where(exiting, ratio, jnp.inf), axis=-1)
    parallel_ok = jnp.all(jnp.where(~entering & ~exiting, num >= 0, True), axis=-1)
    hit = (t_in <= t_out) & parallel_ok & jnp.isfinite(t_in)
    return hit, jnp.maximum(_RAY_TOP_M - t_in, 0.0)


def render_poses(world: World, pos_m, quat, active, colour, image_size: int = geometry.IMAGE_SIZE,
                 pixel_size_m: float = geometry.PIXEL_SIZE_M, windowed: bool | None = None) -> Obs:
    """Observation of slots at poses.

    pos_m [O, 3], quat [O, 4] (w, x, y, z), active [O] bool, colour [O, 3] uint8.
    ``image_size`` x ``pixel_size_m`` should cover the 0.448 m workspace (tests use coarser grids).
    ``windowed`` (default: where the window is smaller than the image): cast only the rays of the
    :func:`piece_window_px` square around each piece, the same rays and the same arithmetic as the
    whole image (about 12x fewer at 2 mm pixels: 66 x 66 of 224 x 224).
    """
    piece_slot, planes = pool_pieces(world)
    centre_b, _ = pool_piece_bounds(world)
    pos_m, quat, active = jnp.asarray(pos_m, jnp.float32), jnp.asarray(quat, jnp.float32), jnp.asarray(active, bool)
    win = min(piece_window_px(world, pixel_size_m), image_size)
    if windowed is None:
        windowed = win < image_size
    if not windowed:
        win = image_size  # the whole image: the window at (0, 0)
    rot = _quat_to_mat(quat)  # [O, 3, 3]

    def coords(start, lo):  # pixel-centre coordinates of pixels start .. start + win - 1 (m)
        return lo + ((start + jnp.arange(win)).astype(jnp.float32) + 0.5) * pixel_size_m

    def piece(carry, inp):
        depth, seg = carry  # [N, N]
        slot, hp, c_b = inp
        c = rot[slot] @ c_b + pos_m[slot]
        start = [jnp.clip(jnp.floor((c[k] - lo) / pixel_size_m).astype(jnp.int32) - win // 2, 0, image_size - win)
                 for k, lo in ((0, geometry.X_MIN), (1, geometry.Y_MIN))]
        d_old = jax.lax.dynamic_slice(depth, start, (win, win))
        s_old = jax.lax.dynamic_slice(seg, start, (win, win))
        hit, z = _piece_hits(hp, rot[slot], pos_m[slot], coords(start[0], geometry.X_MIN),
                             coords(start[1], geometry.Y_MIN))
        closer = hit & active[slot] & (z > d_old)
        return (jax.lax.dynamic_update_slice(depth, jnp.where(closer, z, d_old), start),
                jax.lax.dynamic_update_slice(seg, jnp.where(closer, slot + 1, s_old), start)), None

    shape = (image_size, image_size)
    init = (jnp.zeros(shape, jnp.float32), jnp.zeros(shape, jnp.int32))
    (depth, seg), _ = jax.lax.scan(piece, init, (jnp.asarray(piece_slot), jnp.asarray(planes), jnp.asarray(centre_b)))
    palette = jnp.concatenate([jnp.zeros((1, 3), jnp.uint8), jnp.asarray(colour, jnp.uint8)])
    return Obs(colour=palette[seg], depth=depth, seg=seg)


def render_qpos(world: World, qpos, active, colour, **kw) -> Obs:
    """Observation of slots at free-joint configurations qpos [O, 7] ``(x, y, z, qw, qx, qy, qz)``, as
    a state's ``slot_qpos()`` and the datasets' ``qpos_before`` hold them (``kw``: render_poses')."""
    return render_poses(world, qpos[:, :3], qpos[:, 3:7], active, colour, **kw)


def observe(world: World, state: SimState, image_size: int = geometry.IMAGE_SIZE,
            pixel_size_m: float = geometry.PIXEL_SIZE_M, windowed: bool | None = None) -> Obs:
    """The observation of a simulation state. Jittable; ``jax.vmap`` over states."""
    return render_qpos(world, state.slot_qpos(), state.active, state.colour, image_size=image_size,
                       pixel_size_m=pixel_size_m, windowed=windowed)


def render_planar(world: World, poses, active, colour, **kw) -> Obs:
    """Observation of objects resting flat at planar poses [O, 3] (x_m, y_m, yaw_rad)."""
    z = jnp.asarray(world.half_height_m)
    pos = jnp.concatenate([poses[:, :2], z[:, None]], -1)
    return render_poses(world, pos, geometry.quat_from_yaw(poses[:, 2]), active, colour, **kw)
