"""Planners with one interface: observation -> action.

Every planner is a pure function

    plan(params, key, obs, active, target_slot, hparams, prev_push=None, prev_valid=None) -> PlanOutput

built by a ``make_*_planner(nets, ...)`` factory from abstract network callables (``NetFns``), so
the same code runs with stub networks (tests, benchmarks) or the real GN / DIPN (``search.models``).
``prev_push`` is the last executed push (VFT's consecutive priority push; "random push then
grasp" alternates on it); ``prev_valid`` [] bool says whether the last action was a push.

* ``make_vft_planner``: VFT (anchors §5.1-5.3): grasp if target Q > 0.8, else MCTS over pushes.
  The transition is DIPN + imagination by default; ``sim_transition`` swaps in a simulator
  (the "physics oracle") with the same search.
* ``make_dipn_planner``: DIPN + GN clutter removal (anchors §5.4): grasp if max Q >= 0.7, else the
  push maximising the sum of predicted Q (that also raises the max), thresholds 0.9 / 0.5.
* ``make_one_step_retrieval_planner``: VFT's one-step DIPN baseline: target-focused max Q,
  threshold 0.8, a random legal push if no push improves.
* ``make_grasp_only_planner``: GN argmax.
* ``make_random_push_planner``: a random legal push, then a grasp.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from mjx_clutter import geometry
from mjx_clutter.push_candidates import (
    PushCandidateConfig,
    dipn_config,
    sample_push_candidates,
    vft_config,
)
from mjx_clutter.types import GraspAction, Obs, PushAction, tree_where
from search.guard import when
from search.tree import Expansion, Pick, SearchConfig, SearchHParams, SearchModel, SearchRoot, take_node
from search.tree_picture import tree_summary
from search.vft import random_valid, run_search

GRASP = 0
PUSH = 1
NUM_ROTATIONS = 16


@struct.dataclass
class NetFns:
    """Abstract network callables (all unbatched; planners vmap them over K candidates).

    grasp_q_fn(params, obs) -> [16, H, W] grasp Q (rotation k = angle k * pi / 8)
    target_q_fn(q_map, obs, target_slot) -> [16, H, W] target-focused Q
    push_predict_fn(params, obs, active, pushes [K]) -> [K, O, 3] world (dx_m, dy_m, dyaw_rad)
    imagine_fn(obs, deltas [O, 3], active) -> Obs after moving each slot by its delta
        (rotation about the slot's mask centroid in ``obs``; deltas compose additively)
    target_pixels_fn(obs, deltas [O, 3], active, target_slot) -> [] int, optional: the target's
        pixels in ``imagine_fn(obs, deltas, active).seg`` without the whole image (the VFT
        model's legality count); None = count them on the imagined image
    focused_q_fn(params, obs, target_slot, ref) -> [16, H, W], optional: the target-focused Q
        the planners score imagined children with, in place of ``target_q_fn(grasp_q_fn(...))``
        (e.g. the GN on a window around the target); None = that composition
    focus_ref_fn(params, root_obs) -> ref, optional: what ``focused_q_fn`` reads of the
        observation the children were imagined from (computed once per decision); None = no ref
    focused_window_fn(params, obs, target_slot, ref) -> ([16, n, n], [2] int corner), optional:
        ``focused_q_fn``'s map on the n px square at that image pixel only, where the map is 0
        everywhere else (what the planners' max and sum then read, without the whole maps)
    """

    grasp_q_fn: Callable = struct.field(pytree_node=False)
    target_q_fn: Callable = struct.field(pytree_node=False)
    push_predict_fn: Callable = struct.field(pytree_node=False)
    imagine_fn: Callable = struct.field(pytree_node=False)
    target_pixels_fn: Callable | None = struct.field(pytree_node=False, default=None)
    focused_q_fn: Callable | None = struct.field(pytree_node=False, default=None)
    focus_ref_fn: Callable | None = struct.field(pytree_node=False, default=None)
    focused_window_fn: Callable | None = struct.field(pytree_node=False, default=None)


def net_fns_on(nets: NetFns, inner: Callable[[Any], Any]) -> NetFns:
    """``nets`` taking a params wrapper ``p``: the wrapped callables get ``inner(p)``."""
    return NetFns(
        grasp_q_fn=lambda p, obs: nets.grasp_q_fn(inner(p), obs),
        target_q_fn=nets.target_q_fn,
        push_predict_fn=lambda p, obs, active, pushes: nets.push_predict_fn(inner(p), obs, active, pushes),
        imagine_fn=nets.imagine_fn,
        target_pixels_fn=nets.target_pixels_fn,
        focused_q_fn=None if nets.focused_q_fn is None else (
            lambda p, obs, target_slot, ref: nets.focused_q_fn(inner(p), obs, target_slot, ref)),
        focus_ref_fn=None if nets.focus_ref_fn is None else (lambda p, obs: nets.focus_ref_fn(inner(p), obs)),
        focused_window_fn=None if nets.focused_window_fn is None else (
            lambda p, obs, target_slot, ref: nets.focused_window_fn(inner(p), obs, target_slot, ref)),
    )


def focus_ref(nets: NetFns, params, root_obs: Obs):
    """``nets.focus_ref_fn`` of the observation a planner imagines its children from (None
    without a ``focused_q_fn`` or a ``focus_ref_fn``)."""
    if nets.focused_q_fn is None or nets.focus_ref_fn is None:
        return None
    return nets.focus_ref_fn(params, root_obs)


@struct.dataclass
class PlannerHParams:
    """Traced planner thresholds (one struct for every planner; each reads what it needs).

    grasp_q_threshold:  grasp when the (target) Q passes it (VFT sim 0.8 with >, DIPN 0.7 with >=)
    push_sum_ratio:     DIPN: grasp anyway if ratio * best push's Q sum < current Q sum (0.9) ...
    push_min_q:         ... and the best push's max Q > this (0.5)
    min_target_px:      VFT legality: the target keeps more than this many pixels (50)
    workspace_margin_m: legality: objects whose centre was inside the workspace shrunk by this
                        must stay inside (VFT PUSH_BUFFER 0.05 m = [25, 199] px)
    search:             SearchHParams of the VFT tree search
    """

    grasp_q_threshold: jax.Array | float = 0.8
    push_sum_ratio: jax.Array | float = 0.9
    push_min_q: jax.Array | float = 0.5
    min_target_px: jax.Array | float = 50.0
    workspace_margin_m: jax.Array | float = 0.05
    search: SearchHParams = None  # type: ignore[assignment]

    @staticmethod
    def vft(**kw) -> PlannerHParams:
        kw.setdefault("search", SearchHParams.vft())
        return _as_f32(PlannerHParams(**kw))

    @staticmethod
    def dipn(**kw) -> PlannerHParams:
        kw.setdefault("grasp_q_threshold", 0.7)
        kw.setdefault("search", SearchHParams.vft())
        return _as_f32(PlannerHParams(**kw))


def _as_f32(tree):
    def cast(x):
        x = jnp.asarray(x)
        return x if x.dtype == bool else x.astype(jnp.float32)

    return jax.tree.map(cast, tree)


@struct.dataclass
class PlanOutput:
    """kind: [] int32 GRASP (0) or PUSH (1); grasp / push: the action of each kind (only the one
    named by ``kind`` is meant); q: [] the current observation's (target) grasp Q; info: planner-
    specific diagnostics (fixed keys per planner)."""

    kind: jax.Array
    grasp: GraspAction
    push: PushAction
    q: jax.Array
    info: dict


@struct.dataclass
class PoseDeltaState:
    """Search node state: cumulative per-slot motion relative to the root observation.

    delta: [O, 3] (dx_m, dy_m, dyaw_rad); active: [O] bool.
    """

    delta: jax.Array
    active: jax.Array


# --------------------------------------------------------------------------------------------
# shared pieces
# --------------------------------------------------------------------------------------------


def grasp_from_q_map(q_map: jax.Array, depth: jax.Array) -> tuple[GraspAction, jax.Array]:
    """Argmax of a [16, H, W] Q map -> (GraspAction, q). World xy of the pixel centre,
    angle k * pi / 8, z = max(depth(pixel) - 0.04, 0.005) m."""
    r, h, w = q_map.shape
    i = jnp.argmax(q_map.reshape(-1))
    k, rc = jnp.divmod(i, h * w)
    row, col = jnp.divmod(rc, w)
    xy = geometry.pixel_to_world(jnp.stack([row, col]).astype(jnp.float32))
    z = jnp.maximum(depth[row, col] - 0.04, 0.005)
    angle = k.astype(jnp.float32) * (2.0 * math.pi / r)  # 16 rotations: k * pi / 8
    return GraspAction.make(xy, angle, z), q_map.reshape(-1)[i]


def slot_centroids_m(seg: jax.Array, num_slots: int) -> tuple[jax.Array, jax.Array]:
    """seg [H, W] -> world centroids [O, 2] (metres) and pixel counts [O]."""
    h, w = seg.shape
    ids = jnp.arange(1, num_slots + 1, dtype=seg.dtype)
    m = (seg[None] == ids[:, None, None]).astype(jnp.float32)
    n = m.sum((1, 2))
    rows = jnp.arange(h, dtype=jnp.float32)[:, None]
    cols = jnp.arange(w, dtype=jnp.float32)[None, :]
    safe = jnp.maximum(n, 1.0)
    rc = jnp.stack([(m * rows).sum((1, 2)) / safe, (m * cols).sum((1, 2)) / safe], -1)
    return geometry.pixel_to_world(rc), n


def stay_in_workspace(centre_m, before_delta, after_delta, visible, margin_m) -> jax.Array:
    """VFT's legality: no visible object inside the shrunk workspace is moved out of it.
    centre_m [O, 2] at delta 0, before_delta [O, 3], after_delta [..., O, 3] -> [...] bool."""
    before = geometry.in_workspace(centre_m + before_delta[:, :2], margin_m)
    after = geometry.in_workspace(centre_m + after_delta[..., :2], margin_m)
    return ~jnp.any(visible & before & ~after, axis=-1)


def _unless(pred, fn, *args):
    """fn(*args) unless pred (then zeros of the same structure); skips the work when unbatched
    (``guard.when``: under vmap, without broadcasting the nets' parameters over the batch)."""
    return when(~jnp.asarray(pred), fn, *args)


def _quantise(push: PushAction, on: bool) -> PushAction:
    if not on:
        return push
    step = math.pi / 8
    return push.replace(angle_rad=jnp.round(push.angle_rad / step) * step)


def _child_q(nets: NetFns, params, child_obs: Obs, target_slot, focused: bool, ref=None):
    """[K] max Q (target-focused or raw) and [K] Q sums of K imagined observations (``ref``:
    ``focus_ref`` of their root, for ``nets.focused_q_fn``)."""
    if focused and nets.focused_window_fn is not None:  # the map is 0 outside its window
        fn = lambda o: nets.focused_window_fn(params, o, target_slot, ref)[0]
        q_maps = jax.vmap(fn)(child_obs)
        return jnp.maximum(q_maps.max((1, 2, 3)), 0.0), q_maps.sum((1, 2, 3))
    if focused and nets.focused_q_fn is not None:
        q_maps = jax.vmap(nets.focused_q_fn, in_axes=(None, 0, None, None))(params, child_obs, target_slot, ref)
        return q_maps.max((1, 2, 3)), q_maps.sum((1, 2, 3))
    q_maps = jax.vmap(nets.grasp_q_fn, in_axes=(None, 0))(params, child_obs)
    if focused:
        q_maps = jax.vmap(nets.target_q_fn, in_axes=(0, 0, None))(q_maps, child_obs, target_slot)
    return q_maps.max((1, 2, 3)), q_maps.sum((1, 2, 3))


# --------------------------------------------------------------------------------------------
# VFT: search model over pose deltas
# --------------------------------------------------------------------------------------------

Transition = Callable[[Any, jax.Array, PoseDeltaState, Obs, PushAction], PoseDeltaState]


def dipn_transition(nets: NetFns) -> Transition:
    """Child states from DIPN: one batched prediction on the node's imagined observation."""

    def transition(params, key, state: PoseDeltaState, obs: Obs, pushes: PushAction) -> PoseDeltaState:
        del key
        k = pushes.angle_rad.shape[0]
        d = nets.push_predict_fn(params, obs, state.active, pushes)  # [K, O, 3]
        delta = state.delta[None] + d
        delta = delta.at[..., 2].set(geometry.wrap_angle(delta[..., 2]))
        return PoseDeltaState(delta, jnp.broadcast_to(state.active, (k,) + state.active.shape))

    return transition


def oracle_transition(sim_transition: Callable) -> Transition:
    """Wrap ``sim_transition(params, key, node_state, actions[K]) -> child_states`` (a simulator
    stepping K copies of the scene) as a search transition (the "physics oracle")."""

    def transition(params, key, state, obs, pushes):
        del obs
        return sim_transition(params, key, state, pushes)

    return transition


def make_vft_model(
    nets: NetFns,
    root_obs: Obs,
    root_active: jax.Array,
    target_slot: jax.Array,
    hparams: PlannerHParams,
    num_candidates: int,
    candidate_config: PushCandidateConfig,
    transition: Transition | None = None,
    observe_fn: Callable[[PoseDeltaState], Obs] | None = None,
    candidate_batch: int | None = None,
    ref=None,
) -> SearchModel:
    """SearchModel whose node state is ``PoseDeltaState``; images are re-imagined from the root.

    expand: image of the node -> K candidates -> ONE transition call on K -> K imagined images ->
    ONE batched GN call -> target-focused max Q per child; legal = candidate valid, no object
    leaves the workspace, target keeps > min_target_px pixels.
    propose: expand without the GN call (reward zeros [K]); score(params, state): the target-
    focused max Q of one node state's imagined image (``_child_q`` on a batch of one, the code
    ``expand`` runs on K), for ``SearchConfig(score_children="visited")``.
    candidate_batch: predict, imagine and score the K children this many at a time (``lax.map``)
    instead of all at once: the same children (the transition is called per chunk with the same
    key), a K / candidate_batch smaller peak memory per expansion. None: all K at once.
    With ``nets.target_pixels_fn`` (and no ``observe_fn``), ``propose`` and ``pick`` count the
    target's pixels in each child (the legality rule) with it instead of imagining every child.
    ref: ``focus_ref(nets, params, root_obs)`` for ``nets.focused_q_fn`` (None without one).
    """
    if candidate_batch is not None and candidate_batch < 1:
        raise ValueError(f"candidate_batch must be >= 1 or None, got {candidate_batch}")

    def chunked(fn, xs):
        """fn over the leading axis of xs (fn maps a batch to a batch), candidate_batch at a time."""
        n = jax.tree.leaves(xs)[0].shape[0]
        if candidate_batch is None or n <= candidate_batch:
            return fn(xs)
        one = lambda x: jax.tree.map(lambda y: y[0], fn(jax.tree.map(lambda y: y[None], x)))
        return jax.lax.map(one, xs, batch_size=candidate_batch)
    transition = dipn_transition(nets) if transition is None else transition
    centre_m, count = slot_centroids_m(root_obs.seg, root_active.shape[0])  # once per search

    def observe(state: PoseDeltaState) -> Obs:
        if observe_fn is not None:
            return observe_fn(state)
        img = nets.imagine_fn(root_obs, state.delta, state.active)
        at_root = jnp.all(state.delta == 0.0)
        return tree_where(at_root, root_obs, img)

    def candidates(key, state: PoseDeltaState, prev_push, prev_valid):
        """(K candidate pushes, their validity before prediction, the node's image, transition key)."""
        k_cand, k_tr = jax.random.split(key)
        obs = observe(state)
        pushes, valid, _ = sample_push_candidates(
            k_cand, obs, state.active, num_candidates, candidate_config, prev_push, prev_valid, target_slot
        )
        return pushes, valid, obs, k_tr

    windowed = nets.target_pixels_fn is not None and observe_fn is None

    def child_target_px(child: PoseDeltaState) -> jax.Array:
        """[n] target pixels in each child's imagined image, without the images."""
        count_one = lambda d, a: nets.target_pixels_fn(root_obs, d, a, target_slot)
        return jax.vmap(count_one)(child.delta, child.active)

    def outcomes(params, k_tr, state: PoseDeltaState, obs, pushes, valid, images: bool = True):
        """Predicted child states [n], their imagined observations [n] (None unless ``images``
        or not ``windowed``), legality [n]."""
        visible = state.active & (count > 0)

        def some(pv):
            pushes, valid = pv
            child = transition(params, k_tr, state, obs, pushes)
            if images or not windowed:
                child_obs = jax.vmap(observe)(child)
                target_px = jnp.sum(child_obs.seg == (jnp.asarray(target_slot) + 1), axis=(1, 2))
            else:
                child_obs, target_px = None, child_target_px(child)
            legal = (
                valid
                & stay_in_workspace(centre_m, state.delta, child.delta, visible, hparams.workspace_margin_m)
                & (target_px > hparams.min_target_px)
            )
            return child, child_obs, legal

        return chunked(some, (pushes, valid))

    def children(params, key, state: PoseDeltaState, prev_push, prev_valid, images: bool = True):
        """(Expansion with zero rewards, the K imagined child observations or None)."""
        pushes, valid, obs, k_tr = candidates(key, state, prev_push, prev_valid)
        child, child_obs, legal = outcomes(params, k_tr, state, obs, pushes, valid, images)
        zero = jnp.zeros(legal.shape, jnp.float32)
        return Expansion(pushes, child, zero, legal, jnp.zeros_like(legal)), child_obs

    def pick(params, key, pick_key, state: PoseDeltaState, prev_push, prev_valid, m: int, live=True) -> Pick:
        """A uniformly random legal child: the first legal one in a random order of the valid
        candidates, predicted m at a time until one is legal (a while loop: under vmap every
        episode runs as many rounds as the slowest; usually one). ``live`` False (a roll-out that
        has stopped, whose pick a vmapped ``lax.cond`` still runs) ends the loop after the first
        round, so an episode without any legal child does not hold the whole batch for K / m rounds."""
        pushes, valid, obs, k_tr = candidates(key, state, prev_push, prev_valid)
        k = valid.shape[0]
        m = max(1, min(m, k))
        rounds = -(-k // m)
        order = jnp.argsort(jnp.where(valid, jax.random.uniform(pick_key, (k,)), 2.0))  # valid ones first
        order = jnp.concatenate([order, jnp.zeros(rounds * m - k, order.dtype)])
        in_range = jnp.arange(rounds * m) < k

        def chunk(r):
            idx = jax.lax.dynamic_slice(order, (r * m,), (m,))
            ok = jax.lax.dynamic_slice(in_range, (r * m,), (m,)) & valid[idx]
            child, _, legal = outcomes(params, k_tr, state, obs, take_node(pushes, idx), ok, images=False)
            j = jnp.argmax(legal)
            return Pick(take_node(pushes, idx[j]), take_node(child, j), jnp.any(legal), jnp.asarray(False))

        def body(c):
            r, _, _ = c
            pk = chunk(r)
            return r + 1, pk.alive, pk

        first = chunk(0)
        live = jnp.asarray(live)
        more = lambda c: live & ~c[1] & (c[0] < rounds)
        _, _, pk = jax.lax.while_loop(more, body, (jnp.int32(1), first.alive, first))
        return pk

    def propose(params, key, state: PoseDeltaState, prev_push, prev_valid) -> Expansion:
        return children(params, key, state, prev_push, prev_valid, images=False)[0]

    def expand(params, key, state: PoseDeltaState, prev_push, prev_valid) -> Expansion:
        exp, child_obs = children(params, key, state, prev_push, prev_valid)
        q = chunked(lambda o: _child_q(nets, params, o, target_slot, True, ref)[0], child_obs)
        return exp.replace(reward=q)

    def score(params, state: PoseDeltaState) -> jax.Array:
        one = jax.tree.map(lambda x: x[None], observe(state))
        q, _ = _child_q(nets, params, one, target_slot, True, ref)
        return q[0]

    return SearchModel(expand=expand, propose=propose, score=score, pick=pick)


def make_vft_planner(
    nets: NetFns,
    num_candidates: int = 64,
    search_config: SearchConfig = SearchConfig(),
    candidate_config: PushCandidateConfig = vft_config(),
    sim_transition: Callable | None = None,
    observe_fn_factory: Callable[[Obs], Callable[[PoseDeltaState], Obs]] | None = None,
    candidate_batch: int | None = None,
    foresight: int = 3,
):
    """VFT: grasp the target if its Q > threshold, else search (``search_config``) and push.

    ``candidate_batch``: children per chunk of an expansion (``make_vft_model``); bounds the
    memory of many episodes planning at once (256 x 64 children at once did not fit one H100).

    ``sim_transition(params, key, node_state, actions[K]) -> child PoseDeltaState [K]`` replaces
    DIPN with a simulator (physics oracle); ``observe_fn_factory(root_obs)`` optionally replaces
    imagination for rendering node states. info: searched, value, merged, root_visits,
    ``foresight`` (``root_foresight``: the ``foresight`` root children with the best returns)
    and ``tree`` (``tree_picture.tree_summary``: [N] arrays of the final tree), both for
    pictures and both zeros when the planner grasped without searching.
    """
    transition = None if sim_transition is None else oracle_transition(sim_transition)
    if foresight < 0:
        raise ValueError(f"foresight must be >= 0 root children, got {foresight}")

    def plan(params, key, obs: Obs, active, target_slot, hparams: PlannerHParams,
             prev_push: PushAction | None = None, prev_valid=None) -> PlanOutput:
        num_slots = active.shape[0]
        q_map = nets.target_q_fn(nets.grasp_q_fn(params, obs), obs, target_slot)
        grasp, q = grasp_from_q_map(q_map, obs.depth)
        observe_fn = None if observe_fn_factory is None else observe_fn_factory(obs)
        root = SearchRoot.make(
            PoseDeltaState(jnp.zeros((num_slots, 3), jnp.float32), active), q, prev_push, prev_valid
        )
        grasp_now = q > hparams.grasp_q_threshold

        def search(params, key, root):
            model = make_vft_model(nets, obs, active, target_slot, hparams, num_candidates, candidate_config,
                                   transition, observe_fn, candidate_batch, focus_ref(nets, params, obs))
            return run_search(model, search_config, params, key, root, hparams.search)

        # a select, not guard.when(parts=): the search's own dense calls would run on chunks of a chunk
        out = _unless(grasp_now, search, params, key, root)
        do_grasp = grasp_now | ~out.valid
        return PlanOutput(
            kind=jnp.where(do_grasp, GRASP, PUSH).astype(jnp.int32),
            grasp=grasp,
            push=out.action,
            q=q,
            info=dict(searched=~grasp_now, value=out.value, merged=out.merged, root_visits=out.root_visits,
                      imagined_q=out.reward,
                      foresight=root_foresight(out, foresight),
                      tree=tree_summary(out.tree, out.child_index)),
        )

    return plan


def root_foresight(out, n: int) -> dict:
    """The ``n`` visited root children with the best single returns, best first (the executed
    child is the first unless a consecutive grandchild was merged into it).

    Returns dict(child [n] int32, valid [n] bool (visited), value [n] f32 (best return, 0 where
    not valid), visits [n] int32, push_start_m [n, 2], push_end_m [n, 2], delta [n, O, 3] and
    active [n, O] (the child's ``PoseDeltaState`` relative to the root observation)).
    """
    state = take_node(out.tree.children_state, 0)
    score = jnp.where(out.root_visits > 0, out.root_best, -jnp.inf)
    return _top_pushes(score, out.root_best, out.root_visits, take_node(out.tree.children_action, 0),
                       state.delta, state.active, n)


def _top_pushes(score, value, visits, pushes: PushAction, delta, active, n: int) -> dict:
    """The foresight dict (``root_foresight``) of the ``n`` of K candidates with the highest
    ``score`` [K] (-inf: not shown), best first; value, visits [K], delta [K, O, 3], active [K, O]."""
    n = min(n, score.shape[0])
    if n > 0:
        best, idx = jax.lax.top_k(score, n)
    else:
        best, idx = jnp.zeros((0,), jnp.float32), jnp.zeros((0,), jnp.int32)
    push = take_node(pushes, idx)
    valid = jnp.isfinite(best)
    return dict(child=idx.astype(jnp.int32), valid=valid, value=jnp.where(valid, value[idx], 0.0),
                visits=visits[idx], push_start_m=push.start_xy_m, push_end_m=push.end_xy_m,
                delta=delta[idx], active=active[idx])


# --------------------------------------------------------------------------------------------
# one-step planners
# --------------------------------------------------------------------------------------------


def _one_step_children(nets, params, key, obs, active, num_candidates, cfg, prev_push, prev_valid,
                       target_slot=None, quantise: bool = False):
    """K candidates (turned to the executed one of 16 directions when ``quantise``, so each one's
    imagined outcome is that of the push executed), their validity [K], deltas [K, O, 3] and imagined
    observations."""
    pushes, valid, _ = sample_push_candidates(
        key, obs, active, num_candidates, cfg, prev_push, prev_valid, target_slot
    )
    pushes = _quantise(pushes, quantise)
    deltas = nets.push_predict_fn(params, obs, active, pushes)  # [K, O, 3]
    child_obs = jax.vmap(nets.imagine_fn, in_axes=(None, 0, None))(obs, deltas, active)
    return pushes, valid, deltas, child_obs


def one_step_foresight(score, value, pushes: PushAction, deltas, active, n: int) -> dict:
    """``root_foresight``'s dict for a one-step planner: the ``n`` candidates with the highest
    ``score`` [K] (-inf = not legal), best first, with ``value`` [K] and their predicted deltas
    [K, O, 3]; visits are -1 (no search)."""
    k = score.shape[0]
    return _top_pushes(score, value, jnp.full((k,), -1, jnp.int32), pushes, deltas,
                       jnp.broadcast_to(active, (k,) + active.shape), n)


def make_dipn_planner(
    nets: NetFns,
    num_candidates: int = 64,
    candidate_config: PushCandidateConfig = dipn_config(),
    quantise_push_angle: bool = False,
    foresight: int = 3,
):
    """DIPN + GN clutter removal (dipn:push_main.py:124-170). ``target_slot`` is ignored.

    Grasp if max Q >= threshold (0.7) or <= 1 object is visible. Otherwise every legal candidate
    is predicted, imagined and scored by GN; qualifying pushes raise the max Q; the best by Q sum
    is pushed unless none qualifies or (0.9 * its sum < current sum and its max Q > 0.5).
    Legal: no visible object's predicted centre + 2 x delta leaves [25, 199] px (DIPN's check).
    info: best_sum, best_max, current_sum, num_qualifying, and ``foresight``
    (``one_step_foresight``: the ``foresight`` legal pushes with the highest Q sums, value = the
    max Q of each imagined outcome).
    """

    def plan(params, key, obs: Obs, active, target_slot, hparams: PlannerHParams,
             prev_push: PushAction | None = None, prev_valid=None) -> PlanOutput:
        del target_slot
        num_slots = active.shape[0]
        q_map = nets.grasp_q_fn(params, obs)
        grasp, q = grasp_from_q_map(q_map, obs.depth)
        current_sum = q_map.sum()
        centre_m, count = slot_centroids_m(obs.seg, num_slots)
        visible = active & (count >= candidate_config.min_object_px)
        grasp_now = (q >= hparams.grasp_q_threshold) | (jnp.sum(visible) <= 1)

        def evaluate(params, key):
            pushes, valid, deltas, child_obs = _one_step_children(
                nets, params, key, obs, active, num_candidates, candidate_config, prev_push, prev_valid,
                quantise=quantise_push_angle,
            )
            moved = centre_m[None] + 2.0 * deltas[..., :2]
            ok = geometry.in_workspace(moved, hparams.workspace_margin_m) | ~visible
            legal = valid & jnp.all(ok, -1)
            maxes, sums = _child_q(nets, params, child_obs, None, False)
            return pushes, legal, maxes, sums, deltas

        pushes, legal, maxes, sums, deltas = _unless(grasp_now, evaluate, params, key)
        qualify = legal & (maxes > q)
        best = jnp.argmax(jnp.where(qualify, sums, -jnp.inf))
        any_q = jnp.any(qualify)
        keep_grasp = (hparams.push_sum_ratio * sums[best] < current_sum) & (maxes[best] > hparams.push_min_q)
        do_grasp = grasp_now | ~any_q | keep_grasp
        push = jax.tree.map(lambda x: x[best], pushes)
        return PlanOutput(
            kind=jnp.where(do_grasp, GRASP, PUSH).astype(jnp.int32),
            grasp=grasp,
            push=push,
            q=q,
            info=dict(best_sum=sums[best], best_max=maxes[best], current_sum=current_sum, imagined_q=maxes[best],
                      num_qualifying=jnp.sum(qualify),
                      foresight=one_step_foresight(jnp.where(legal, sums, -jnp.inf), maxes, pushes, deltas,
                                                   active, foresight)),
        )

    return plan


def make_one_step_retrieval_planner(
    nets: NetFns,
    num_candidates: int = 64,
    candidate_config: PushCandidateConfig = vft_config(),
    quantise_push_angle: bool = True,
    foresight: int = 3,
):
    """VFT's one-step DIPN baseline (vft:collect_train_grasp_data.py:339-470): grasp if target Q
    >= threshold (0.8); else the legal push whose imagined image has the highest target-focused
    max Q; a random legal push if none improves; grasp if no push is legal. The executed angle is
    quantised to 16 directions as in the original; unlike the original, the candidates are turned
    before DIPN predicts them, so the push chosen is the push imagined. info: best_q, improved, and ``foresight``
    (``one_step_foresight``: the legal pushes with the highest target Q after them)."""

    def plan(params, key, obs: Obs, active, target_slot, hparams: PlannerHParams,
             prev_push: PushAction | None = None, prev_valid=None) -> PlanOutput:
        num_slots = active.shape[0]
        q_map = nets.target_q_fn(nets.grasp_q_fn(params, obs), obs, target_slot)
        grasp, q = grasp_from_q_map(q_map, obs.depth)
        grasp_now = q >= hparams.grasp_q_threshold
        k_cand, k_rand = jax.random.split(key)

        def evaluate(params, key):
            pushes, valid, deltas, child_obs = _one_step_children(
                nets, params, key, obs, active, num_candidates, candidate_config, prev_push, prev_valid,
                target_slot, quantise=quantise_push_angle,
            )
            centre_m, count = slot_centroids_m(obs.seg, num_slots)
            visible = active & (count > 0)
            zero = jnp.zeros((num_slots, 3), jnp.float32)
            target_px = jnp.sum(child_obs.seg == (jnp.asarray(target_slot) + 1), axis=(1, 2))
            legal = (
                valid
                & stay_in_workspace(centre_m, zero, deltas, visible, hparams.workspace_margin_m)
                & (target_px > hparams.min_target_px)
            )
            tq, _ = _child_q(nets, params, child_obs, target_slot, True, focus_ref(nets, params, obs))
            return pushes, legal, tq, deltas

        pushes, legal, tq, deltas = _unless(grasp_now, evaluate, params, k_cand)
        best = jnp.argmax(jnp.where(legal, tq, -jnp.inf))
        improved = jnp.any(legal) & (tq[best] > q)
        choice = jnp.where(improved, best, random_valid(k_rand, legal))
        do_grasp = grasp_now | ~jnp.any(legal)
        push = jax.tree.map(lambda x: x[choice], pushes)
        return PlanOutput(
            kind=jnp.where(do_grasp, GRASP, PUSH).astype(jnp.int32),
            grasp=grasp,
            push=push,
            q=q,
            info=dict(best_q=tq[best], improved=improved, imagined_q=tq[choice],
                      foresight=one_step_foresight(jnp.where(legal, tq, -jnp.inf), tq, pushes, deltas, active,
                                                   foresight)),
        )

    return plan


def make_grasp_only_planner(nets: NetFns, target_focused: bool = True):
    """Always grasp at the GN argmax (target-focused for retrieval, raw for clutter removal)."""

    def plan(params, key, obs: Obs, active, target_slot, hparams: PlannerHParams,
             prev_push: PushAction | None = None, prev_valid=None) -> PlanOutput:
        del key, active, hparams, prev_push, prev_valid
        q_map = nets.grasp_q_fn(params, obs)
        if target_focused:
            q_map = nets.target_q_fn(q_map, obs, target_slot)
        grasp, q = grasp_from_q_map(q_map, obs.depth)
        return PlanOutput(jnp.int32(GRASP), grasp, PushAction.make(jnp.zeros(2), 0.0), q, dict())

    return plan


def make_random_push_planner(
    nets: NetFns,
    num_candidates: int = 64,
    candidate_config: PushCandidateConfig = vft_config(),
    target_focused: bool = True,
):
    """A uniformly random legal push candidate, then a grasp: pushes when the previous action was
    not a push (``prev_valid`` False / None), the Q is below ``grasp_q_threshold`` and a candidate
    exists; otherwise grasps at the GN argmax."""

    def plan(params, key, obs: Obs, active, target_slot, hparams: PlannerHParams,
             prev_push: PushAction | None = None, prev_valid=None) -> PlanOutput:
        q_map = nets.grasp_q_fn(params, obs)
        if target_focused:
            q_map = nets.target_q_fn(q_map, obs, target_slot)
        grasp, q = grasp_from_q_map(q_map, obs.depth)
        k_cand, k_pick = jax.random.split(key)
        pushes, valid, _ = sample_push_candidates(k_cand, obs, active, num_candidates, candidate_config)
        pick = random_valid(k_pick, valid)
        if prev_push is None:
            pushed_last = jnp.asarray(False)
        elif prev_valid is None:
            pushed_last = jnp.asarray(True)
        else:
            pushed_last = jnp.asarray(prev_valid, bool)
        do_grasp = pushed_last | ~jnp.any(valid) | (q >= hparams.grasp_q_threshold)
        return PlanOutput(
            kind=jnp.where(do_grasp, GRASP, PUSH).astype(jnp.int32),
            grasp=grasp,
            push=jax.tree.map(lambda x: x[pick], pushes),
            q=q,
            info=dict(num_valid=jnp.sum(valid)),
        )

    return plan
