"""Adapter: the real networks of ``nets/`` as the planners' ``NetFns``.

    nets = make_net_fns(GNConfig(), DIPNConfig())
    params = NetParams(gn=init_gn(k1, gn_cfg), dipn=init_dipn(k2, dipn_cfg, num_slots))
    plan = make_vft_planner(nets, num_candidates=64)

``grasp_q_fn`` = ``nets.gn.grasp_q_map`` (16 rotations in one batch), ``target_q_fn`` = VFT's
target post-processing ``nets.gn.target_grasp_q``, ``push_predict_fn`` = ``nets.dipn.
predict_world_deltas`` vmapped over the K pushes (one batched DIPN call), ``imagine_fn`` =
``nets.imagine.imagine`` warping by the slot masks of the given observation. With
``finger_check``, grasps that would land a finger on an object score 0 (``grasp_q_fn``); with
``one_object``, grasps whose jaws would close across two objects do too.
"""

from __future__ import annotations

from typing import Any, Literal

import jax
import jax.numpy as jnp
from flax import struct

from nets.dipn import DIPNConfig, init_dipn, predict_world_deltas
from nets.gn import (
    FingerCheck,
    GNConfig,
    TargetGraspConfig,
    check_window,
    crop_window,
    frame_norm_stats,
    grasp_check_map,
    grasp_q_map,
    grasp_q_window,
    grasp_q_window_maps,
    init_gn,
    one_object_map,
    target_grasp_q,
    target_grasp_q_window,
)
from nets.imagine import imagine, target_pixels
from search.planners import NetFns


@struct.dataclass
class NetParams:
    """Parameters of both networks; every ``NetFns`` callable receives the whole struct."""

    gn: Any
    dipn: Any


def init_net_params(key: jax.Array, gn_config: GNConfig = GNConfig(), dipn_config: DIPNConfig = DIPNConfig(),
                    num_slots: int = 2) -> NetParams:
    """Random parameters of GN and DIPN."""
    k1, k2 = jax.random.split(key)
    return NetParams(gn=init_gn(k1, gn_config), dipn=init_dipn(k2, dipn_config, num_slots))


def make_net_fns(
    gn_config: GNConfig = GNConfig(),
    dipn_config: DIPNConfig = DIPNConfig(),
    target_config: TargetGraspConfig = TargetGraspConfig(),
    finger_check: FingerCheck | None = None,
    one_object: bool = False,
    gn_rotation_batch: int | None = None,
    target_window_px: int | None = 96,
    target_q_window_px: int | None = 64,
    gn_window_px: int | None = None,
    gn_window_align: int = 32,
    gn_window_stats: Literal["frame", "cells"] = "cells",
    window_scores: bool = True,
) -> NetFns:
    """``NetFns`` over ``NetParams`` backed by nets.gn / nets.dipn / nets.imagine.

    finger_check: if given, grasps whose fingers would land on something, or whose jaws would
    close on nothing (``nets.gn.grasp_check_map`` of the observation's depth; ``min_held_m`` = 0
    keeps only the finger rule) get Q = 0 in every map the planners read.
    one_object: grasps whose closing jaws would sweep over two objects or more (``nets.gn.
    one_object_map`` of the observation's segmentation, the jaws of ``finger_check`` or of the
    default gripper) get Q = 0 as well.
    gn_rotation_batch: GN rotations per pass (``grasp_q_map(rotation_batch=)``; None = all R):
    bounds the memory of many episodes' GN maps at once.
    target_window_px: ``target_pixels_fn`` counts a child's target pixels in this window around
    the target (``nets.imagine.target_pixels``: exact for targets up to 12.9 cm across at 96 px,
    every object of both libraries) instead of imagining the whole image; None = no such fn.
    target_q_window_px: ``target_q_fn`` applies VFT's target rules in this window around the
    target (``nets.gn.target_grasp_q(window_px=)``: the same map for targets up to 12.6 cm across
    at 64 px) instead of in every rotated frame whole; None = the whole frames.
    gn_window_px: the search scores its imagined children (``focused_q_fn``) with the GN run on
    this square of each rotated frame around the target (``nets.gn.grasp_q_window``, with
    ``target_q_window_px`` (default 64) as its window and ``gn_window_align`` as its grid), its
    head's GroupNorm normalising with statistics from the root's frames (``focus_ref_fn`` =
    ``nets.gn.frame_norm_stats``, one whole-frame GN pass per decision; ``gn_window_stats``): about (gn_window_px /
    padded_size)^2 of the GN's work per child, an approximation of the whole-frame map. The
    planners' own grasp at the root still reads the whole frame. None: whole frames.
    gn_window_stats: "cells" (the default): the child's own values in the square's middle with
    the root's everywhere else (``frame_norm_stats(cells=True)``), which follow what a push
    changes near the target; "frame": the root's whole-frame statistics (biased upwards on the
    benchmark scenes' push children, docs/benchmarks.md).
    window_scores: with ``gn_window_px`` and ``target_q_window_px``, the planners read their
    children's best Q from the window's maps alone (``focused_window_fn``, the same max and sum)
    instead of maps of the whole image that are 0 outside the window. False: the whole maps.
    """
    if gn_window_stats not in ("frame", "cells"):
        raise ValueError(f"gn_window_stats must be 'frame' or 'cells', got {gn_window_stats!r}")
    jaws = finger_check or FingerCheck()
    r, p = gn_config.num_rotations, gn_config.padded_size
    window = target_q_window_px or 64
    if gn_window_px is not None:
        check_window(gn_config, window, gn_window_px, gn_window_align)

    def grasp_q_fn(params: NetParams, obs):
        return checked(grasp_q_map(params.gn, obs, config=gn_config, rotation_batch=gn_rotation_batch), obs)

    def checked(q, obs, origin=None):
        """q with the checks' blocked grasps at 0: whole maps, or (``origin``) the window's at that corner."""
        at = (lambda m: m) if origin is None else (lambda m: crop_window(m, origin, q.shape[-1], False))
        if finger_check is not None:
            q = jnp.where(at(grasp_check_map(obs.depth, r, p, finger_check)), q, 0.0)
        if one_object:
            q = jnp.where(at(one_object_map(obs.seg, r, p, jaws)), q, 0.0)
        return q

    def target_q_fn(q_map, obs, target_slot):
        return target_grasp_q(q_map, obs.seg, target_slot, padded_size=gn_config.padded_size,
                              post=target_config, window_px=target_q_window_px)

    def focused_q_fn(params: NetParams, obs, target_slot, ref):
        q = grasp_q_window(params.gn, obs, target_slot, config=gn_config, window_px=window, net_px=gn_window_px,
                           align=gn_window_align, frame_stats=ref, rotation_batch=gn_rotation_batch)
        return target_q_fn(checked(q, obs), obs, target_slot)

    def focused_window_fn(params: NetParams, obs, target_slot, ref):
        """``focused_q_fn``'s maps on its window only: ([R, n, n], [2] corner), the rest of its map 0."""
        q, origin = grasp_q_window_maps(params.gn, obs, target_slot, config=gn_config, window_px=window,
                                        net_px=gn_window_px, align=gn_window_align, frame_stats=ref,
                                        rotation_batch=gn_rotation_batch)
        q = target_grasp_q_window(checked(q, obs, origin), origin, obs.seg, target_slot, padded_size=p,
                                  post=target_config)
        return q, origin

    def focus_ref_fn(params: NetParams, root_obs):
        return frame_norm_stats(params.gn, root_obs, config=gn_config, rotation_batch=gn_rotation_batch,
                                cells=gn_window_stats == "cells")

    def push_predict_fn(params: NetParams, obs, active, pushes):
        one = lambda p: predict_world_deltas(params.dipn, obs, active, p, config=dipn_config)
        return jax.vmap(one)(pushes)

    def imagine_fn(obs, deltas, active):
        return imagine(obs, obs.seg, deltas, active)

    def target_pixels_fn(obs, deltas, active, target_slot):
        return target_pixels(obs, obs.seg, deltas, active, target_slot, target_window_px)

    return NetFns(grasp_q_fn=grasp_q_fn, target_q_fn=target_q_fn, push_predict_fn=push_predict_fn,
                  imagine_fn=imagine_fn, target_pixels_fn=None if target_window_px is None else target_pixels_fn,
                  focused_q_fn=None if gn_window_px is None else focused_q_fn,
                  focused_window_fn=(focused_window_fn if window_scores and gn_window_px is not None
                                     and target_q_window_px is not None else None),
                  focus_ref_fn=None if gn_window_px is None else focus_ref_fn)
