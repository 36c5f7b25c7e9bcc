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


def _slot_sources(obs: Obs, masks: jax.Array, rotation_rad: jax.Array, translation_px: jax.Array,
                  pivot_px: jax.Array, active: jax.Array, grid: jax.Array):
    """For destination pixels ``grid`` [..., 2] (row, col): each slot's nearest source pixel
    (ri, ci [O, ...] int32), whether it is one of that slot's pixels (hit [O, ...]) and its depth
    (-inf where not), under p' = R(rotation_i) (p - pivot_i) + pivot_i + translation_i."""
    h, w = obs.depth.shape
    extra = (1,) * (grid.ndim - 1)
    pivot = pivot_px.reshape((-1,) + extra + (2,))
    src = image_ops.rotate_points(grid[None] - pivot - translation_px.reshape((-1,) + extra + (2,)),
                                  -rotation_rad.reshape((-1,) + extra)) + pivot  # [O, ..., 2]
    ri, ci = jnp.round(src[..., 0]), jnp.round(src[..., 1])
    inside = (ri >= 0) & (ri <= h - 1) & (ci >= 0) & (ci <= w - 1)
    ri = jnp.clip(ri, 0, h - 1).astype(jnp.int32)
    ci = jnp.clip(ci, 0, w - 1).astype(jnp.int32)
    slot = jnp.arange(masks.shape[0]).reshape((-1,) + extra)
    # one gather per slot and pixel: each slot's depth on its own pixels, -inf elsewhere (the same for
    # every candidate of a vmapped call, so computed once); depths are finite, so -inf means "not the slot's"
    slot_depth = jnp.where(masks, obs.depth[None], -jnp.inf)[slot, ri, ci]
    hit = inside & (slot_depth > -jnp.inf) & active.reshape((-1,) + extra)
    return ri, ci, hit, jnp.where(hit, slot_depth, -jnp.inf)


def warp_objects(obs: Obs, masks: jax.Array, rotation_rad: jax.Array, translation_px: jax.Array,
                 pivot_px: jax.Array, active: jax.Array) -> Obs:
    """Move object i's pixels by p' = R(rotation_i) (p - pivot_i) + pivot_i + translation_i.

    masks [O, H, W] bool, rotation_rad [O], translation_px / pivot_px [O, 2] (row, col),
    active [O] bool (inactive slots are not drawn). Returns the composited Obs.
    """
    h, w = obs.depth.shape
    ri, ci, hit, height = _slot_sources(obs, masks, rotation_rad, translation_px, pivot_px, active,
                                        image_ops.pixel_grid(h, w))  # [O, H, W]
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
    masks, centroid, d_px = _slot_motion(seg_or_masks, deltas_world)
    return warp_objects(obs, masks, deltas_world[:, 2], d_px, centroid, active)


def _slot_motion(seg_or_masks: jax.Array, deltas_world: jax.Array):
    """(masks [O, H, W], centroids [O, 2] px, translations [O, 2] px) of deltas_world [O, 3]."""
    masks = slot_masks(seg_or_masks, deltas_world.shape[0])
    centroid, _ = image_ops.mask_centroids(masks)
    return masks, centroid, deltas_world[:, :2] / geometry.PIXEL_SIZE_M  # (x, y) m -> (row, col) px


def target_pixels(obs: Obs, seg_or_masks: jax.Array, deltas_world: jax.Array, active: jax.Array,
                  target_slot: jax.Array, window_px: int = 96) -> jax.Array:
    """[] int32: the pixels of slot ``target_slot`` in ``imagine(obs, seg_or_masks, deltas_world,
    active).seg``, composited only in a ``window_px`` square around where the target's motion takes
    the midpoint of its mask's bounding box.

    Exact whenever every pixel of the target's mask lies within window_px / 2 - 2.21 px of that
    midpoint (a destination pixel's source rounds to within sqrt(2) / 2 px of a mask pixel, the
    window's corner to within 1/2 px of the moved midpoint, and the window's last row and column
    sit window_px / 2 - 1 px past it): with the bounding box's half diagonal at most 45.8 px, 96 px
    holds any object up to 12.9 cm across (at most 11.2 cm in both libraries).
    Costs (window_px / 224)^2 of an imagined image: the search's legality count of each child.
    """
    h, w = obs.depth.shape
    masks, centroid, d_px = _slot_motion(seg_or_masks, deltas_world)
    first, last = image_ops.mask_box_corners(masks[target_slot])
    pivot = centroid[target_slot]
    mid = (first + last).astype(jnp.float32) / 2.0
    centre = image_ops.rotate_points(mid - pivot, deltas_world[target_slot, 2]) + pivot + d_px[target_slot]
    grid = jnp.round(centre) - window_px // 2 + image_ops.pixel_grid(window_px, window_px)  # [n, n, 2]
    on_image = (grid[..., 0] >= 0) & (grid[..., 0] <= h - 1) & (grid[..., 1] >= 0) & (grid[..., 1] <= w - 1)
    _, _, hit, height = _slot_sources(obs, masks, deltas_world[:, 2], d_px, centroid, active, grid)
    target_wins = hit.any(0) & (jnp.argmax(height, axis=0) == target_slot)  # first slot on ties, as imagine
    return jnp.sum(on_image & target_wins).astype(jnp.int32)
