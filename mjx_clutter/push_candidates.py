"""Push candidates for look-ahead search, sampled from a segmentation image (fixed shape, jittable).

Two recipes (anchors §2.3), selected by ``PushCandidateConfig.variant``:

* ``"vft"`` (VFT, ``action_utils_mask.sample_actions``): per visible object, the centroid and the
  PCA axis give **4 axis pushes** (along +-axis and +-normal, towards the centre); **contour
  pushes** at ``contour_count`` points equally spaced along the contour (arc length), minus those
  within ``axis_exclusion_rad`` of the 4 axis directions (about 8 per object); and one
  **"consecutive" priority push** that continues the previous push through the object whose
  upstream contour lies within ``consecutive_dist_m`` of the previous push's end. Each start is
  ``_adjust_push_start_point``'s: the farthest mask pixel inside the pusher's swept band
  (+-``band_half_px``) plus ``start_offset_px`` (12 px). Filters: start pixel inside
  [``bound_min_px``, ``bound_max_px``] and a (2h+1)^2 window (11 x 11) free of depth >
  ``occupied_depth_m`` (the priority push is exempt from the clearance test).
* ``"dipn"`` (DIPN, ``action_utils_mask.sample_actions``): contour points every
  ``contour_spacing_px`` (15) px of contour, start ``start_offset_px`` (15 px) outward along the
  centre -> point ray, pushing towards the centre; bounds [10, 214], 13 x 13 clearance.

Contours are found jittably: the contour point in direction phi is the farthest object pixel whose
centre lies within 0.71 px of the ray from the centroid (a ray march done as one reduction over a
``crop_px`` square crop around each object). Equal-arc-length selection over ``num_rays`` rays
stands in for "every n-th contour pixel".

Output order (the search expands candidates lowest index first, as VFT pops its list from the
end): the priority push, then the axis pushes, then the contour pushes; within each group the
target's pushes come first, the rest in random order (``shuffle``) or slot order. Invalid
candidates are moved behind the valid ones; the K slots are the first K of that order.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

from mjx_clutter import geometry
from mjx_clutter.types import Obs, PushAction


@struct.dataclass
class PushCandidateConfig:
    """Candidate recipe. Ints/strings are static (change the compiled code), floats are traced."""

    variant: str = struct.field(pytree_node=False, default="vft")  # "vft" | "dipn"
    num_rays: int = struct.field(pytree_node=False, default=48)  # rays used to trace a contour
    max_contour_pushes: int = struct.field(pytree_node=False, default=12)  # per object
    crop_px: int = struct.field(pytree_node=False, default=64)  # object crop side (px)
    shuffle: bool = struct.field(pytree_node=False, default=True)
    contour_count: int = struct.field(pytree_node=False, default=12)  # vft: points per contour
    push_length_m: float = 0.074
    push_z_m: float = 0.01
    start_offset_px: float = 12.0  # vft: beyond the farthest band pixel; dipn: beyond the point
    band_half_px: float = 8.0  # pusher radius (0.015 m), half-width of the swept band
    axis_exclusion_rad: float = 0.3  # vft: contour pushes this close to an axis push are dropped
    contour_spacing_px: float = 15.0  # dipn: one push every this many px of contour
    clearance_half_px: float = 5.0  # window (2h+1)^2: 11 x 11 (vft), 13 x 13 (dipn)
    bound_min_px: float = 5.0
    bound_max_px: float = 219.0
    consecutive_dist_m: float = 0.05
    min_object_px: float = 10.0  # objects with fewer visible pixels get no candidates
    occupied_depth_m: float = geometry.OCCUPIED_DEPTH_M


def vft_config(**kw) -> PushCandidateConfig:
    """VFT's recipe (anchors §2.3, VFT column)."""
    return PushCandidateConfig(**kw)


def dipn_config(**kw) -> PushCandidateConfig:
    """DIPN's recipe: every 15th contour point, 15 px outward, 13 x 13 clearance, bounds [10, 214],
    10 cm pushes (DIPN's sim executes 0.10 m)."""
    base = dict(
        variant="dipn",
        max_contour_pushes=16,
        shuffle=False,
        push_length_m=0.10,
        start_offset_px=15.0,
        clearance_half_px=6.0,
        bound_min_px=10.0,
        bound_max_px=214.0,
    )
    base.update(kw)
    return PushCandidateConfig(**base)


def num_raw_candidates(num_slots: int, config: PushCandidateConfig) -> int:
    """Size of the candidate pool before truncation to K (K >= this keeps every candidate)."""
    if config.variant == "vft":
        return 1 + num_slots * (4 + config.max_contour_pushes)
    return num_slots * config.max_contour_pushes


# --------------------------------------------------------------------------------------------
# helpers (pixel space: float (row, col))
# --------------------------------------------------------------------------------------------


def _object_stats(seg: jax.Array, active: jax.Array, cfg: PushCandidateConfig):
    """Centroids [O, 2] px, pixel counts [O], validity [O]."""
    num_slots = active.shape[0]
    h, w = seg.shape
    ids = jnp.arange(1, num_slots + 1, dtype=seg.dtype)
    masks = (seg[None] == ids[:, None, None]).astype(jnp.float32)  # [O, H, W]
    rows = jnp.arange(h, dtype=jnp.float32)[:, None]
    cols = jnp.arange(w, dtype=jnp.float32)[None, :]
    count = masks.sum((1, 2))
    safe = jnp.maximum(count, 1.0)
    cr = (masks * rows).sum((1, 2)) / safe
    cc = (masks * cols).sum((1, 2)) / safe
    ok = active & (count >= cfg.min_object_px)
    return jnp.stack([cr, cc], -1), count, ok


def _crops(seg: jax.Array, centroid: jax.Array, crop: int):
    """Per-object crops: mask [O, C, C] bool and pixel offsets from the centroid [O, C, C, 2]."""
    num_slots = centroid.shape[0]
    pad = crop // 2 + 1
    padded = jnp.pad(seg, pad)
    tl = jnp.round(centroid).astype(jnp.int32) - crop // 2  # [O, 2] image coords of crop (0, 0)
    ij = jnp.stack(jnp.meshgrid(jnp.arange(crop), jnp.arange(crop), indexing="ij"), -1)

    def one(o, tl_o, c_o):
        patch = jax.lax.dynamic_slice(padded, (tl_o[0] + pad, tl_o[1] + pad), (crop, crop))
        offs = (tl_o[None, None, :] + ij).astype(jnp.float32) - c_o[None, None, :]
        return patch == o + 1, offs

    return jax.vmap(one)(jnp.arange(num_slots), tl, centroid)


def _pca_angle(mask: jax.Array, offs: jax.Array) -> jax.Array:
    """Principal-axis angle [O] (radians, pixel (row, col) frame = world (x, y) frame)."""
    m = mask.astype(jnp.float32)
    n = jnp.maximum(m.sum((1, 2)), 1.0)
    dr, dc = offs[..., 0], offs[..., 1]
    srr = (m * dr * dr).sum((1, 2)) / n
    scc = (m * dc * dc).sum((1, 2)) / n
    src = (m * dr * dc).sum((1, 2)) / n
    return 0.5 * jnp.arctan2(2.0 * src, srr - scc)


def _band_max(mask, offs, dirs, half_width):
    """Farthest projection of object pixels inside a band around rays from the centroid.

    mask [O, C, C], offs [O, C, C, 2], dirs [O, D, 2] unit vectors, half_width scalar px.
    Returns [O, D] px (0 where the band holds no pixel).
    """
    # two-term dot products written out: 3x faster on a CPU than einsum's contraction over 2
    r, c = offs[:, None, ..., 0], offs[:, None, ..., 1]  # [O, 1, C, C]
    d0, d1 = dirs[..., 0][..., None, None], dirs[..., 1][..., None, None]  # [O, D, 1, 1]
    proj = r * d0 + c * d1  # [O, D, C, C] along the ray
    lat = c * d0 - r * d1  # across it
    inside = mask[:, None] & (jnp.abs(lat) <= half_width) & (proj >= 0.0)
    return jnp.max(jnp.where(inside, proj, 0.0), axis=(2, 3))


def _unit(angle):
    return jnp.stack([jnp.cos(angle), jnp.sin(angle)], -1)


def _clear(occ_integral, start_px, half):
    """[...] bool: the (2h+1)^2 window around the rounded start holds no occupied pixel."""
    h1 = occ_integral.shape[0] - 1
    w1 = occ_integral.shape[1] - 1
    rc = jnp.round(start_px).astype(jnp.int32)
    hh = jnp.round(half).astype(jnp.int32)
    r0 = jnp.clip(rc[..., 0] - hh, 0, h1)
    r1 = jnp.clip(rc[..., 0] + hh + 1, 0, h1)
    c0 = jnp.clip(rc[..., 1] - hh, 0, w1)
    c1 = jnp.clip(rc[..., 1] + hh + 1, 0, w1)
    s = occ_integral
    total = s[r1, c1] - s[r0, c1] - s[r1, c0] + s[r0, c0]
    return total == 0


def _in_bounds(start_px, cfg):
    rc = jnp.round(start_px)
    return jnp.all((rc >= cfg.bound_min_px) & (rc <= cfg.bound_max_px), axis=-1)


def _select_contour(radius, angles, cfg: PushCandidateConfig):
    """Pick contour points by arc length. radius/angles [O, M] -> indices [O, Kc], valid [O, Kc]."""
    m = radius.shape[1]
    pts = radius[..., None] * _unit(angles)  # [O, M, 2]
    seg_len = jnp.linalg.norm(pts - jnp.roll(pts, 1, axis=1), axis=-1)  # [O, M], j-1 -> j
    seg_len = seg_len.at[:, 0].set(0.0)
    arc = jnp.cumsum(seg_len, axis=1)  # arc length at point j, arc[0] = 0
    perimeter = arc[:, -1] + jnp.linalg.norm(pts[:, 0] - pts[:, -1], axis=-1)
    if cfg.variant == "vft":
        spacing = jnp.maximum(perimeter / cfg.contour_count, 1e-6)[:, None]
    else:
        spacing = jnp.asarray(cfg.contour_spacing_px, jnp.float32)
    bucket = jnp.floor(arc / spacing)
    prev = jnp.concatenate([jnp.full_like(bucket[:, :1], -1.0), bucket[:, :-1]], axis=1)
    sel = (bucket > prev) & (radius > 0.0)
    order = jnp.where(sel, jnp.arange(m)[None], m + jnp.arange(m)[None])
    idx = jnp.argsort(order, axis=1)[:, : cfg.max_contour_pushes]
    return idx, jnp.take_along_axis(sel, idx, axis=1)


def sample_push_candidates(
    key: jax.Array,
    obs: Obs,
    active: jax.Array,
    num_candidates: int,
    config: PushCandidateConfig = PushCandidateConfig(),
    prev_push: PushAction | None = None,
    prev_valid: jax.Array | None = None,
    target_slot: jax.Array | None = None,
) -> tuple[PushAction, jax.Array, jax.Array]:
    """Sample K push candidates from one observation.

    Args:
      key: PRNG key (orders candidates within a group when ``config.shuffle``).
      obs: Obs with seg [H, W] int32 (slot + 1, 0 = table) and depth [H, W] float32 metres.
      active: [O] bool, slots that exist.
      num_candidates: K (static).
      config: the recipe (``vft_config()`` / ``dipn_config()``).
      prev_push: the previously executed push (scalar PushAction) for VFT's consecutive priority
        push; ``None`` = no priority push.
      prev_valid: [] bool, whether ``prev_push`` is meaningful (default True when given).
      target_slot: [] int, slot whose pushes are ordered first in each group (-1 / None: none).

    Returns:
      pushes: PushAction with leading [K] (start_xy_m [K, 2] world metres, angle_rad [K], ...).
      valid: [K] bool.
      slot: [K] int32, the object slot each push aims at (-1 where invalid).
    """
    cfg = config
    num_slots = active.shape[0]
    h, w = obs.seg.shape
    centroid, _, obj_ok = _object_stats(obs.seg, active, cfg)
    mask, offs = _crops(obs.seg, centroid, cfg.crop_px)
    axis = _pca_angle(mask, offs)  # [O]

    # contour radius along num_rays rays starting at the PCA axis
    m = cfg.num_rays
    ray_angles = axis[:, None] + (2.0 * math.pi / m) * jnp.arange(m, dtype=jnp.float32)[None]
    radius = _band_max(mask, offs, _unit(ray_angles), 0.71)  # [O, M]
    cidx, csel = _select_contour(radius, ray_angles, cfg)  # [O, Kc]
    c_angle = jnp.take_along_axis(ray_angles, cidx, axis=1)
    c_radius = jnp.take_along_axis(radius, cidx, axis=1)
    c_dir = _unit(c_angle)  # outward: start side

    occ = (obs.depth > cfg.occupied_depth_m).astype(jnp.int32)
    occ_integral = jnp.pad(jnp.cumsum(jnp.cumsum(occ, 0), 1), ((1, 0), (1, 0)))

    starts, dirs_out, valids, slots, groups, exempt = [], [], [], [], [], []
    slot_ids = jnp.arange(num_slots, dtype=jnp.int32)

    if cfg.variant == "vft":
        # exclude contour points near the 4 axis directions
        rel = jnp.mod(c_angle - axis[:, None], math.pi / 2)
        near_axis = jnp.minimum(rel, math.pi / 2 - rel) < cfg.axis_exclusion_rad
        csel = csel & ~near_axis
        a_angle = axis[:, None] + jnp.array([0.0, math.pi / 2, -math.pi / 2, math.pi])[None]
        a_dir = _unit(a_angle)  # [O, 4]
        prev_ok = jnp.asarray(prev_push is not None)
        if prev_push is not None:
            prev_dir = prev_push.direction  # world (x, y) == pixel (row, col) directions
            prev_end_px = geometry.world_to_pixel(prev_push.end_xy_m)
            if prev_valid is not None:
                prev_ok = prev_ok & jnp.asarray(prev_valid)
        else:
            prev_dir = jnp.array([1.0, 0.0])
            prev_end_px = jnp.zeros(2)
        p_dir = jnp.broadcast_to(-prev_dir, (num_slots, 1, 2))  # start side: upstream
        dirs = jnp.concatenate([a_dir, c_dir, p_dir], axis=1)  # [O, 4 + Kc + 1, 2]
        band = _band_max(mask, offs, dirs, cfg.band_half_px)
        nk = cfg.max_contour_pushes
        a_dist = jnp.ceil(band[:, :4]) + cfg.start_offset_px
        c_dist = c_radius + jnp.ceil(jnp.maximum(band[:, 4 : 4 + nk] - c_radius, 0.0)) + cfg.start_offset_px
        p_touch = jnp.ceil(band[:, -1])
        a_start = jnp.round(centroid[:, None] + a_dist[..., None] * a_dir)
        c_start = jnp.round(centroid[:, None] + c_dist[..., None] * c_dir)
        # priority push: the object whose upstream contour is closest to the previous end
        p_contact = jnp.round(centroid - p_touch[:, None] * prev_dir[None])
        p_start = jnp.round(centroid - (p_touch + cfg.start_offset_px)[:, None] * prev_dir[None])
        p_dist_px = jnp.linalg.norm(p_contact - prev_end_px[None], axis=-1)
        p_close = obj_ok & (p_dist_px < cfg.consecutive_dist_m / geometry.PIXEL_SIZE_M)
        best = jnp.argmin(jnp.where(p_close, p_dist_px, jnp.inf))
        starts += [p_start[best][None], a_start.reshape(-1, 2), c_start.reshape(-1, 2)]
        dirs_out += [prev_dir[None], -a_dir.reshape(-1, 2), -c_dir.reshape(-1, 2)]
        valids += [
            (prev_ok & p_close[best])[None],
            jnp.repeat(obj_ok, 4),
            (obj_ok[:, None] & csel).reshape(-1),
        ]
        slots += [best[None].astype(jnp.int32), jnp.repeat(slot_ids, 4), jnp.repeat(slot_ids, nk)]
        groups += [jnp.zeros(1, jnp.int32), jnp.ones(4 * num_slots, jnp.int32),
                   jnp.full(nk * num_slots, 2, jnp.int32)]
        exempt += [jnp.ones(1, bool), jnp.zeros(4 * num_slots, bool), jnp.zeros(nk * num_slots, bool)]
    elif cfg.variant == "dipn":
        nk = cfg.max_contour_pushes
        d_start = jnp.round(centroid[:, None] + (c_radius + cfg.start_offset_px)[..., None] * c_dir)
        starts.append(d_start.reshape(-1, 2))
        dirs_out.append(-c_dir.reshape(-1, 2))
        valids.append((obj_ok[:, None] & csel).reshape(-1))
        slots.append(jnp.repeat(slot_ids, nk))
        groups.append(jnp.full(nk * num_slots, 2, jnp.int32))
        exempt.append(jnp.zeros(nk * num_slots, bool))
    else:
        raise ValueError(f"PushCandidateConfig.variant must be 'vft' or 'dipn', got {cfg.variant!r}")

    start = jnp.concatenate(starts)
    direction = jnp.concatenate(dirs_out)
    valid = jnp.concatenate(valids)
    slot = jnp.concatenate(slots)
    group = jnp.concatenate(groups)
    exempt = jnp.concatenate(exempt)
    valid = valid & _in_bounds(start, cfg) & (exempt | _clear(occ_integral, start, cfg.clearance_half_px))

    # pad to K, then order: valid first, group, target first, random/slot order
    raw = start.shape[0]
    if num_candidates > raw:
        extra = num_candidates - raw
        start = jnp.concatenate([start, jnp.zeros((extra, 2))])
        direction = jnp.concatenate([direction, jnp.tile(jnp.array([[1.0, 0.0]]), (extra, 1))])
        valid = jnp.concatenate([valid, jnp.zeros(extra, bool)])
        slot = jnp.concatenate([slot, jnp.full(extra, -1, jnp.int32)])
        group = jnp.concatenate([group, jnp.full(extra, 3, jnp.int32)])
        raw = num_candidates
    rank = jax.random.permutation(key, raw) if cfg.shuffle else jnp.arange(raw)
    is_target = jnp.zeros(raw, bool) if target_slot is None else slot == jnp.asarray(target_slot)
    order_key = (
        (~valid).astype(jnp.int32) * (1 << 26)
        + group * (1 << 22)
        + (~is_target).astype(jnp.int32) * (1 << 21)
        + rank.astype(jnp.int32)
    )
    take = jnp.argsort(order_key, stable=True)[:num_candidates]
    start, direction, valid, slot = start[take], direction[take], valid[take], slot[take]
    slot = jnp.where(valid, slot, -1)
    start_xy = geometry.pixel_to_world(start)
    angle = jnp.arctan2(direction[:, 1], direction[:, 0])
    pushes = PushAction.make(start_xy, angle, cfg.push_length_m, cfg.push_z_m)
    return pushes, valid, slot
