"""Imagination: the observation after predicted object motions, by rigid warping of pixels.

Each object's pixels (colour, depth, seg) move by its SE(2) delta about its mask centroid c:
``p' = R(dyaw) (p - c) + c + d``. Inverse mapping: every destination pixel asks each object
"which of your source pixels lands here?" (nearest), so moved objects have no holes (the
original DIPN forward-copies pixels and then median-blurs). Where several objects land on a
pixel, the higher one (larger depth) wins; pixels no object covers are empty table (0).

Motions about the centroid compose additively: moving by (d1, a1) and then by (d2, a2) about the
*new* centroid equals one move by (d1 + d2, a1 + a2) about the original centroid, so a planner
can keep cumulative deltas per slot and always warp the root observation (no resampling drift).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mjx_clutter import geometry
from mjx_clutter.types import Obs
from nets import image_ops


def slot_masks(seg_or_masks: jax.Array, num_slots: int) -> jax.Array:
    """seg [H, W] (slot + 1, 0 = table) or masks [O, H, W] -> bool masks [O, H, W]."""
    if seg_or_masks.ndim == 2:
        ids = jnp.arange(1, num_slots + 1, dtype=seg_or_masks.dtype)
        return seg_or_masks[None] == ids[:, None, None]
    if seg_or_masks.ndim == 3 and seg_or_masks.shape[0] == num_slots:
        return seg_or_masks.astype(bool)
    raise ValueError(f"expected seg [H, W] or masks [{num_slots}, H, W], got shape {seg_or_masks.shape}")


def warp_objects(obs: Obs, masks: jax.Array, rotation_rad: jax.Array, translation_px: jax.Array,
                 pivot_px: jax.Array, active: jax.Array) -> Obs:
    """Move object i's pixels by p' = R(rotation_i) (p - pivot_i) + pivot_i + translation_i.

    masks [O, H, W] bool, rotation_rad [O], translation_px / pivot_px [O, 2] (row, col),
    active [O] bool (inactive slots are not drawn). Returns the composited Obs.
    """
    h, w = obs.depth.shape
    grid = image_ops.pixel_grid(h, w)[None]  # [1, H, W, 2]
    pivot = pivot_px[:, None, None, :]
    src = image_ops.rotate_points(grid - pivot - translation_px[:, None, None, :],
                                  -rotation_rad[:, None, None]) + pivot  # [O, H, W, 2]
    ri, ci = jnp.round(src[..., 0]), jnp.round(src[..., 1])
    inside = (ri >= 0) & (ri <= h - 1) & (ci >= 0) & (ci <= w - 1)
    ri = jnp.clip(ri, 0, h - 1).astype(jnp.int32)
    ci = jnp.clip(ci, 0, w - 1).astype(jnp.int32)
    slot = jnp.arange(masks.shape[0])[:, None, None]
    hit = inside & masks[slot, ri, ci] & active[:, None, None]  # [O, H, W]
    height = jnp.where(hit, obs.depth[ri, ci], -jnp.inf)
    win = jnp.argmax(height, axis=0)  # [H, W] (first slot on ties)
    any_hit = hit.any(0)
    r_w = jnp.take_along_axis(ri, win[None], 0)[0]
    c_w = jnp.take_along_axis(ci, win[None], 0)[0]
    colour = jnp.where(any_hit[..., None], obs.colour[r_w, c_w], jnp.zeros((), obs.colour.dtype))
    depth = jnp.where(any_hit, obs.depth[r_w, c_w], jnp.zeros((), obs.depth.dtype))
    seg = jnp.where(any_hit, win.astype(obs.seg.dtype) + 1, jnp.zeros((), obs.seg.dtype))
    return Obs(colour=colour, depth=depth, seg=seg)


def imagine(obs: Obs, seg_or_masks: jax.Array, deltas_world: jax.Array, active: jax.Array) -> Obs:
    """The observation after every slot i moves by ``deltas_world[i]`` = (dx_m, dy_m, dyaw_rad).

    obs: current Obs [H, W]; seg_or_masks: seg [H, W] (usually ``obs.seg``) or masks [O, H, W];
    deltas_world [O, 3]; active [O] bool (inactive slots vanish). Rotation is about each mask's
    centroid. Jittable; vmap over K candidates with ``in_axes=(None, None, 0, None)``.
    """
    num_slots = deltas_world.shape[0]
    masks = slot_masks(seg_or_masks, num_slots)
    centroid, _ = image_ops.mask_centroids(masks)
    d_px = deltas_world[:, :2] / geometry.PIXEL_SIZE_M  # (x, y) metres -> (row, col) pixels
    return warp_objects(obs, masks, deltas_world[:, 2], d_px, centroid, active)
