"""Planning on the occupied slots only: a world's O slots compacted to the C its scenes use.

A world has one slot per object its pool can hold (the VFT pool: 29), but a benchmark scene
places a handful of them (VFT simple: 3 to 6). Every per-slot piece of a planner works on all O:
DIPN encodes O object crops per candidate and pairs O x O of them, imagination and the target's
pixel count test each pixel against O masks. ``with_compact_slots`` runs a planner on the first C
slots of a relabelled observation instead: the active slots first, in slot order, then inactive
ones. The nets treat slots alike, inactive slots take no part in any of them, and the order of the
slots kept is unchanged (ties still go to the first slot), so the plan is the same up to float
rounding and the order push candidates are shuffled in (the candidate pool is laid out per slot).

    plan = with_compact_slots(make_vft_planner(nets, 64), num_slots=6)

C must be at least the number of active slots of every observation planned on (a slot's
``active`` only ever goes from True to False in an episode, so the first observation's count
bounds the episode's).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from mjx_clutter.types import Obs


def compact_order(active: jax.Array, num_slots: int) -> jax.Array:
    """[C = num_slots] int32: the slots planned on, active ones first, each group in slot order
    (active [O])."""
    return jnp.argsort(~active, stable=True)[:num_slots].astype(jnp.int32)


def relabel(seg: jax.Array, order: jax.Array, world_slots: int) -> jax.Array:
    """seg [H, W] (slot + 1 of the world's O = ``world_slots``, 0 = table) -> the same pixels labelled
    by their slot's position in ``order`` + 1 (0 for the table and for slots not kept)."""
    kept = jnp.arange(1, order.shape[0] + 1, dtype=seg.dtype)
    lut = jnp.zeros((world_slots + 1,), seg.dtype).at[order + 1].set(kept)
    return lut[jnp.clip(seg, 0, world_slots)]


def compact_target(target_slot: jax.Array, order: jax.Array) -> jax.Array:
    """The target's position in ``order`` ([] int32; -1 where it is not kept, e.g. no target)."""
    at = order == target_slot
    return jnp.where(at.any(), jnp.argmax(at), -1).astype(jnp.int32)


def expand_slot_axis(x: jax.Array, order: jax.Array, world_slots: int, axis: int) -> jax.Array:
    """x with ``axis`` of size C scattered back to the world's O = ``world_slots`` slots at ``order``
    (zeros / False elsewhere)."""
    x = jnp.moveaxis(x, axis, 0)
    full = jnp.zeros((world_slots,) + x.shape[1:], x.dtype).at[order].set(x)
    return jnp.moveaxis(full, 0, axis)


def compact_inputs(obs: Obs, active: jax.Array, num_slots: int) -> tuple[Obs, jax.Array, jax.Array]:
    """(obs relabelled, active [C], order [C]): what a planner sees on ``num_slots`` = C compacted slots."""
    order = compact_order(active, num_slots)
    return obs.replace(seg=relabel(obs.seg, order, active.shape[0])), active[order], order


def with_compact_slots(plan: Callable, num_slots: int) -> Callable:
    """``plan`` (the planners' interface, search.planners) run on ``num_slots`` compacted slots.

    Its info's ``foresight`` (``delta`` [n, C, 3], ``active`` [n, C]) comes back on all O slots;
    nothing else a planner reports has a slot axis.
    """
    if num_slots < 1:
        raise ValueError(f"with_compact_slots: num_slots must be >= 1, got {num_slots}")

    def compacted(params, key, obs: Obs, active, target_slot, hparams, prev_push=None, prev_valid=None):
        o = active.shape[0]
        if num_slots >= o:
            return plan(params, key, obs, active, target_slot, hparams, prev_push, prev_valid)
        obs_c, active_c, order = compact_inputs(obs, active, num_slots)
        out = plan(params, key, obs_c, active_c, compact_target(jnp.asarray(target_slot), order), hparams,
                   prev_push, prev_valid)
        fs = out.info.get("foresight")
        if fs is None:
            return out
        fs = dict(fs, delta=expand_slot_axis(fs["delta"], order, o, -2),
                  active=expand_slot_axis(fs["active"], order, o, -1))
        return out.replace(info=dict(out.info, foresight=fs))

    return compacted
