"""Failed-grasp memory: no retry of a grasp that just failed on a scene it did not change.

The simulator and the planners are deterministic, so after a grasp that fails without moving
anything the next observation is the same image, and every planner picks the same grasp again,
until the episode ends on 10 consecutive failures. (In the originals, real physics noise and
test-time SGD on the failed grasp break that loop.) With the memory on, such a grasp and its
neighbours (a disc of ``radius_px`` at rotations k - w .. k + w and their symmetric twins
k + R/2) score Q = 0 in every GN map the planners read, until the scene changes.

Planners see it through ``NetFns``: ``with_grasp_memory(nets)`` takes ``MemoryParams(inner,
avoid)``, where ``avoid`` [R, H, W] is per episode; ``evaluate.py`` keeps and updates it
(``update_avoid``, jitted, on the device between actions).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjx_clutter import geometry
from nets.gn import crop_window
from search.planners import NetFns, net_fns_on


@dataclasses.dataclass(frozen=True)
class GraspMemoryConfig:
    """on: keep the memory; radius_px: disc around a failed grasp's pixel (2 mm px);
    rotation_window: neighbouring grasp rotations on each side also blocked; q_cap: also score
    Q = 0 for every grasp whose Q is at or below the highest Q that failed on the unchanged scene
    (a failure at Q says the GN's maps overrate this scene up to Q: a planner then pushes, or
    grasps only where the GN is surer)."""

    on: bool = True  # keep the memory of failed grasps per episode
    radius_px: int = 5  # disc blocked around a failed grasp's pixel (2 mm px)
    rotation_window: int = 1  # neighbouring grasp rotations blocked on each side
    q_cap: bool = False  # also drop grasps with Q <= the Q that failed, until the scene changes


@struct.dataclass
class MemoryParams:
    """Planner params with the memory: ``inner`` (what the wrapped NetFns take), ``avoid``
    [R, H, W] bool and ``q_cap`` [] float (-inf: none; :func:`update_q_cap`), one of each per
    episode under the evaluation's vmap."""

    inner: Any
    avoid: jnp.ndarray
    q_cap: jnp.ndarray | float = -jnp.inf


def with_grasp_memory(nets: NetFns) -> NetFns:
    """``NetFns`` over ``MemoryParams``: Q = 0 where ``avoid`` or Q <= ``q_cap``; the rest passes
    ``inner`` on."""
    on_inner = net_fns_on(nets, lambda p: p.inner)
    focused = on_inner.focused_q_fn
    windowed = on_inner.focused_window_fn

    def forget(p, q, avoid=None):
        return jnp.where((p.avoid if avoid is None else avoid) | (q <= p.q_cap), 0.0, q)

    def forget_window(p, obs, target_slot, ref):
        q, origin = windowed(p, obs, target_slot, ref)
        return forget(p, q, crop_window(p.avoid, origin, q.shape[-1], False)), origin

    return on_inner.replace(
        grasp_q_fn=lambda p, obs: forget(p, on_inner.grasp_q_fn(p, obs)),
        focused_q_fn=None if focused is None else (
            lambda p, obs, target_slot, ref: forget(p, focused(p, obs, target_slot, ref))),
        focused_window_fn=None if windowed is None else forget_window)


def with_inner_params(fn):
    """``fn(params, *a)`` (e.g. the oracle's sim transition) taking ``MemoryParams``."""
    return lambda p, *a: fn(p.inner, *a)


@functools.partial(jax.jit, static_argnames="cfg")
def update_avoid(avoid: jax.Array, failed_unchanged: jax.Array, reset: jax.Array, grasp_xy_m: jax.Array,
                 grasp_angle_rad: jax.Array, cfg: GraspMemoryConfig = GraspMemoryConfig()) -> jax.Array:
    """The memory after one action of every episode, computed where ``avoid`` lives (no host copy).

    avoid [B, R, H, W] bool; failed_unchanged [B]: the episode's grasp failed and nothing moved
    (add its grasp); reset [B]: anything else happened (forget). grasp_xy_m [B, 2] world metres,
    grasp_angle_rad [B] (rotation k = angle / (2 pi / R)). Returns the new [B, R, H, W] mask.
    """
    avoid = jnp.asarray(avoid, bool)
    _, r, h, w = avoid.shape
    avoid = avoid & ~jnp.asarray(reset, bool)[:, None, None, None]
    pr_pc = geometry.world_to_pixel(jnp.asarray(grasp_xy_m, jnp.float32))  # [B, 2] continuous
    rows = jnp.arange(h, dtype=jnp.float32)[None, :, None]
    cols = jnp.arange(w, dtype=jnp.float32)[None, None, :]
    disc = (rows - pr_pc[:, 0, None, None]) ** 2 + (cols - pr_pc[:, 1, None, None]) ** 2 <= cfg.radius_px ** 2
    k = jnp.round(jnp.asarray(grasp_angle_rad, jnp.float32) / (2 * math.pi / r)).astype(jnp.int32) % r
    twins = (0, r // 2) if r % 2 == 0 else (0,)
    offsets = jnp.array([dk + t for dk in range(-cfg.rotation_window, cfg.rotation_window + 1) for t in twins])
    blocked_k = (k[:, None] + offsets[None]) % r  # [B, n]
    rot = (blocked_k[:, :, None] == jnp.arange(r)[None, None]).any(1)  # [B, R]
    add = jnp.asarray(failed_unchanged, bool)[:, None, None, None] & rot[:, :, None, None] & disc[:, None]
    return avoid | add


def update_q_cap(q_cap: np.ndarray, failed_unchanged: np.ndarray, reset: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The Q cap after one action of every episode (``GraspMemoryConfig.q_cap``): [B] float, the
    highest Q of the grasps that failed on the scene since it last changed; -inf after anything
    else (``reset``). failed_unchanged, reset [B] bool; q [B]: the planner's Q of each grasp."""
    q_cap = np.where(np.asarray(reset, bool), -np.inf, np.asarray(q_cap, np.float32))
    return np.where(np.asarray(failed_unchanged, bool), np.maximum(q_cap, np.asarray(q, np.float32)),
                    q_cap).astype(np.float32)

