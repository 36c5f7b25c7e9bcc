"""Preallocated search tree for VFT-style MCTS (one tree; a batch of trees is a ``vmap``).

Shape letters: N nodes (= iterations + 1), K push candidates per node (children), m returns kept
per node (VFT: top-3). A batched tree carries a leading B axis on every array.

Everything is a fixed-shape array: node ``i`` is created by iteration ``i - 1`` (root = 0), a
node's K children are predicted together when the node is created (one transition call, one
reward call; with ``SearchConfig.lazy_expand`` when the selection first reaches it) and cached in
``children_*``; a child becomes a node (gets an index) the first time the search walks into it.
No Python objects per node. With ``score_children="visited"`` the reward call is left out of the
expansion and a child's reward is computed (and cached in ``children_reward``) only when it
becomes a node or a roll-out step picks it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from mjx_clutter.geometry import wrap_angle
from mjx_clutter.types import PushAction

ROOT = 0
NO_NODE = -1


@struct.dataclass
class SearchHParams:
    """Traced float hyperparameters (a sweep over them is one compiled program; vmap-able).

    c_uct:                 UCT exploration constant C in mean_top_m + C * sqrt(ln N / n) (VFT: 2)
    discount:              value factor per non-consecutive push (VFT MCTS_DISCOUNT 0.6)
    discount_cons_shallow: factor for a consecutive push at level <= cons_shallow_max_level (1.0)
    discount_cons_deep:    factor for a consecutive push deeper (VFT MCTS_DISCOUNT_CONS 0.8)
    cons_shallow_max_level: level bound for the shallow consecutive factor (2)
    cons_angle_rad:        |d angle| below this (and the distance test) = consecutive (0.2 rad)
    cons_dist_m:           new start within this of the previous end = consecutive (0.05 m)
    terminal_q:            a node with reward >= this is terminal (VFT R*_gp 1.0)
    top_weights:           [m] weights of the sorted top-m returns in the node value (VFT: ones,
                           i.e. the mean of the top 3); the value is the weighted mean over the
                           min(n, m) returns present
    merge_consecutive:     [] bool, execute best child + consecutive grandchild as one push
    """

    c_uct: jax.Array | float = 2.0
    discount: jax.Array | float = 0.6
    discount_cons_shallow: jax.Array | float = 1.0
    discount_cons_deep: jax.Array | float = 0.8
    cons_shallow_max_level: jax.Array | float = 2.0
    cons_angle_rad: jax.Array | float = 0.2
    cons_dist_m: jax.Array | float = 0.05
    terminal_q: jax.Array | float = 1.0
    top_weights: jax.Array = None  # type: ignore[assignment]
    merge_consecutive: jax.Array | bool = True

    @staticmethod
    def vft(top_m: int = 3, **kw) -> SearchHParams:
        """VFT's constants (anchors §5.2): float32 leaves, ``top_weights = ones(top_m)``."""
        kw.setdefault("top_weights", jnp.ones(top_m, jnp.float32))

        def cast(x):
            x = jnp.asarray(x)
            return x if x.dtype == bool else x.astype(jnp.float32)

        return jax.tree.map(cast, SearchHParams(**kw))


@struct.dataclass
class SearchConfig:
    """Static configuration (shapes and code paths)."""

    num_iterations: int = struct.field(pytree_node=False, default=150)
    max_depth: int = struct.field(pytree_node=False, default=4)
    top_m: int = struct.field(pytree_node=False, default=3)
    rollout: str = struct.field(pytree_node=False, default="random")  # "random" | "none"
    backup: str = struct.field(pytree_node=False, default="vft")  # "vft" | "max"
    # "all": every expansion scores its K children (SearchModel.expand). "visited": expansions
    # only propose children (SearchModel.propose) and a child is scored (SearchModel.score) when
    # the search reads its reward: when it becomes a node and when a roll-out step picks it.
    # Same outputs as "all" for the same key; needs rollout="random" (rollout "none" ranks all K
    # children by reward) and a model with propose and score.
    score_children: str = struct.field(pytree_node=False, default="all")  # "all" | "visited"
    # Roll-out steps after the first (whose children never enter the tree) need one uniformly
    # random legal child, not K predictions: with rollout_candidates = m > 0 they call
    # SearchModel.pick, which predicts the candidates in a random order, m at a time, until one
    # is legal. Same distribution of roll-outs, other random draws than m = 0 (which predicts
    # all K at every step). Needs score_children="visited" and model.pick.
    rollout_candidates: int = struct.field(pytree_node=False, default=0)
    # score_children="visited": score the new node and its roll-out's states in one call of
    # SearchModel.score per iteration (vmapped over up to max_depth states) instead of one call per
    # state. Nothing the roll-out draws depends on a score but where it stops, so the search is
    # the same (tests/test_search_tree.py); one episode makes max_depth - 1 fewer sequential calls
    # per iteration, at up to max_depth times the score call's memory (and, where a roll-out
    # stops on a good grasp, the picks after it are made and dropped).
    batch_scores: bool = struct.field(pytree_node=False, default=False)
    # Under vmap (B episodes searching at once) the work only some episodes need in an iteration
    # (a new leaf's expansion, the roll-out picks, the scores: not where selection ended on a
    # terminal node, nor past the depth limit or a roll-out's stop) is computed for every episode
    # and selected, unless dense_parts = P > 0: then the episodes that need it are gathered into
    # chunks of ceil(B / P) (of B x max_depth states for batched scores) and the model runs once
    # per chunk needed (``search.guard.when``). The same search; no effect on one episode.
    dense_parts: int = struct.field(pytree_node=False, default=0)
    # A node's K children are proposed when it is created (its roll-out's first step draws one of
    # them) unless lazy_expand: then that first step is a ``SearchModel.pick`` too and the node's
    # children are proposed only when the selection first reaches it (with the key its creation
    # would have used), as VFT expands a node when it is selected. Leaves never selected again
    # (most of a tree at VFT's budget: 106 of 150 nodes on the bench scene) are never proposed.
    # With the reference pick (``pick_from_propose``) the same tree; with a model's own pick the
    # roll-outs' first draws differ (uniform among the legal children either way). Needs
    # rollout_candidates > 0; under vmap it pays with dense_parts > 0 (or one episode).
    lazy_expand: bool = struct.field(pytree_node=False, default=False)

    @property
    def num_nodes(self) -> int:
        return self.num_iterations + 1


@struct.dataclass
class Expansion:
    """What ``SearchModel.expand`` returns for one node: its K candidate pushes and outcomes.

    actions:  PushAction [K]
    states:   node-state pytree with leading [K] (predicted child states)
    reward:   [K] float, reward of each child state (target grasp Q, in [0, 1+]); zeros from
              ``SearchModel.propose``
    valid:    [K] bool, candidate exists and its predicted outcome is legal
    terminal: [K] bool, extra model-side terminal flag (e.g. target lost); may be all False
    """

    actions: PushAction
    states: Any
    reward: jax.Array
    valid: jax.Array
    terminal: jax.Array


@struct.dataclass
class SearchModel:
    """The search's only view of the world: pure functions, no state.

    expand(params, key, state, prev_push, prev_valid) -> Expansion
        state: one node state (pytree, e.g. per-slot SE(2) pose deltas + active mask);
        prev_push: the PushAction that led to ``state`` (scalar), prev_valid: [] bool.
        Must evaluate all K children with one batched transition call and one reward call.

    Optional, both or neither (needed by ``SearchConfig(score_children="visited")``):

    propose(params, key, state, prev_push, prev_valid) -> Expansion
        ``expand`` without the reward call: same key use, same actions [K], states [K, ...],
        valid [K] and terminal [K]; reward = zeros [K].
    score(params, state) -> [] float
        The reward of ONE node state (no leading K): what ``expand`` gives the child with that
        state, ``score(params, expand(...).states[k]) == expand(...).reward[k]`` (bit for bit if
        the search with "visited" is to equal the one with "all").

    Optional (needed by ``SearchConfig(rollout_candidates=m)``, m > 0):

    pick(params, key, pick_key, state, prev_push, prev_valid, m, live=True) -> Pick
        One child drawn uniformly from the legal children ``propose(params, key, state, ...)``
        would give, predicting as few as m of them (``pick_key`` orders the candidates).
        ``live`` [] bool is False where the roll-out has stopped and the result is discarded
        (under vmap the search's ``lax.cond`` runs the pick anyway): a pick may then return at
        once. ``pick_from_propose(propose)`` is the reference: it predicts all K.
    """

    expand: Callable[..., Expansion] = struct.field(pytree_node=False)
    propose: Callable[..., Expansion] | None = struct.field(pytree_node=False, default=None)
    score: Callable[..., jax.Array] | None = struct.field(pytree_node=False, default=None)
    pick: Callable[..., Pick] | None = struct.field(pytree_node=False, default=None)


@struct.dataclass
class Pick:
    """One roll-out child (``SearchModel.pick``): action PushAction [], state (one node state),
    alive [] bool (some child was legal; else action and state are meaningless), terminal []."""

    action: PushAction
    state: Any
    alive: jax.Array
    terminal: jax.Array


def random_valid(key: jax.Array, valid: jax.Array) -> jax.Array:
    """Uniform index among the True entries of valid [K] (0 if none): the r-th valid one,
    r = floor(u * n_valid), u ~ U[0, 1) drawn from ``key``."""
    n = jnp.sum(valid)
    u = jax.random.uniform(key)
    r = jnp.minimum(jnp.floor(u * n), n - 1).astype(jnp.int32)
    rank = jnp.cumsum(valid.astype(jnp.int32)) - 1
    return jnp.argmax(valid & (rank == r)).astype(jnp.int32)


def pick_from_propose(propose: Callable[..., Expansion]) -> Callable[..., Pick]:
    """The reference ``SearchModel.pick``: all K children proposed, one legal drawn uniformly
    (``random_valid(pick_key, valid)``, the draw of a roll-out step with rollout_candidates 0)."""

    def pick(params, key, pick_key, state, prev_push, prev_valid, m: int, live=True) -> Pick:
        del m, live
        exp = propose(params, key, state, prev_push, prev_valid)
        k = random_valid(pick_key, exp.valid)
        return Pick(take_node(exp.actions, k), take_node(exp.states, k), jnp.any(exp.valid),
                    exp.terminal[k])

    return pick


@struct.dataclass
class SearchRoot:
    """The root of one search: state, its reward, and the previously executed push."""

    state: Any
    reward: jax.Array  # [] target grasp Q of the current observation
    prev_push: PushAction  # [] last executed push (VFT's priority-push input)
    prev_valid: jax.Array  # [] bool

    @staticmethod
    def make(state, reward, prev_push: PushAction | None = None, prev_valid=None) -> SearchRoot:
        if prev_push is None:
            prev_push = PushAction.make(jnp.zeros(2), 0.0)
            prev_valid = False if prev_valid is None else prev_valid
        elif prev_valid is None:
            prev_valid = True
        return SearchRoot(state, jnp.asarray(reward, jnp.float32), prev_push, jnp.asarray(prev_valid))


@struct.dataclass
class Tree:
    """One search tree. Node arrays are [N, ...], child arrays [N, K, ...]."""

    state: Any  # node states, leading [N]
    parent: jax.Array  # [N] int32, NO_NODE for the root and unused slots
    action_index: jax.Array  # [N] int32, index of this node in its parent's children
    depth: jax.Array  # [N] int32 (root 0)
    reward: jax.Array  # [N] f32, reward (grasp Q) of the node's state
    discount: jax.Array  # [N] f32, factor applied when passing a value to the parent
    in_push: PushAction  # [N] the push that led to the node (root: the executed prev push)
    in_push_valid: jax.Array  # [N] bool
    visits: jax.Array  # [N] int32
    top_returns: jax.Array  # [N, m] f32, best returns so far, sorted descending, -inf padded
    expanded: jax.Array  # [N] bool, children_* hold predictions (lazy_expand: once selected)
    terminal: jax.Array  # [N] bool
    used: jax.Array  # [N] bool, slot holds a node
    children_index: jax.Array  # [N, K] int32, NO_NODE until the child becomes a node
    children_action: PushAction  # [N, K]
    children_state: Any  # [N, K, ...]
    children_reward: jax.Array  # [N, K] f32 (score_children="visited": 0 until the child is scored)
    children_valid: jax.Array  # [N, K] bool
    children_terminal: jax.Array  # [N, K] bool

    @property
    def num_nodes(self) -> int:
        return self.parent.shape[-1]

    @property
    def num_children(self) -> int:
        return self.children_index.shape[-1]


def bytes_per_node(tree: Tree) -> float:
    """Memory of the tree divided by its node count (any batch shape)."""
    total = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree))
    lead = tree.parent.size
    return total / lead


def init_tree(root: SearchRoot, root_exp: Expansion, config: SearchConfig, hp: SearchHParams) -> Tree:
    """A tree of ``config.num_nodes`` slots holding only the (expanded) root."""
    n = config.num_nodes
    k = root_exp.reward.shape[0]
    m = config.top_m

    def nodes_like(x):
        x = jnp.asarray(x)
        return jnp.zeros((n,) + x.shape, x.dtype).at[ROOT].set(x)

    def children_like(x):  # x has leading K
        x = jnp.asarray(x)
        return jnp.zeros((n,) + x.shape, x.dtype).at[ROOT].set(x)

    root_terminal = (
        (root.reward >= hp.terminal_q) | ~jnp.any(root_exp.valid) | (config.max_depth <= 0)
    )
    return Tree(
        state=jax.tree.map(nodes_like, root.state),
        parent=jnp.full((n,), NO_NODE, jnp.int32),
        action_index=jnp.full((n,), NO_NODE, jnp.int32),
        depth=jnp.zeros((n,), jnp.int32),
        reward=nodes_like(root.reward.astype(jnp.float32)),
        discount=jnp.ones((n,), jnp.float32),
        in_push=jax.tree.map(nodes_like, root.prev_push),
        in_push_valid=nodes_like(jnp.asarray(root.prev_valid, bool)),
        visits=jnp.zeros((n,), jnp.int32),
        top_returns=jnp.full((n, m), -jnp.inf, jnp.float32),
        expanded=nodes_like(jnp.asarray(True)),
        terminal=nodes_like(root_terminal),
        used=nodes_like(jnp.asarray(True)),
        children_index=jnp.full((n, k), NO_NODE, jnp.int32),
        children_action=jax.tree.map(children_like, root_exp.actions),
        children_state=jax.tree.map(children_like, root_exp.states),
        children_reward=children_like(root_exp.reward.astype(jnp.float32)),
        children_valid=children_like(root_exp.valid.astype(bool)),
        children_terminal=children_like(root_exp.terminal.astype(bool)),
    )


# --------------------------------------------------------------------------------------------
# rules shared by the search, the final-action choice and the tests
# --------------------------------------------------------------------------------------------


def is_consecutive(prev: PushAction, new: PushAction, hp: SearchHParams) -> jax.Array:
    """VFT's test: |d angle| < cons_angle_rad and new start within cons_dist_m of prev end.

    (The caller adds VFT's "parent level > 0" condition.) Angles are compared wrapped.
    """
    dang = jnp.abs(wrap_angle(new.angle_rad - prev.angle_rad))
    dist = jnp.linalg.norm(new.start_xy_m - prev.end_xy_m, axis=-1)
    return (dang < hp.cons_angle_rad) & (dist < hp.cons_dist_m)


def edge_discount(consecutive: jax.Array, child_level: jax.Array, hp: SearchHParams) -> jax.Array:
    """Factor on a value passed from a child at ``child_level`` to its parent (VFT nodes.py)."""
    cons = jnp.where(
        child_level <= hp.cons_shallow_max_level, hp.discount_cons_shallow, hp.discount_cons_deep
    )
    return jnp.where(consecutive, cons, hp.discount).astype(jnp.float32)


def top_value(top_returns: jax.Array, visits: jax.Array, weights: jax.Array) -> jax.Array:
    """Weighted mean of the top min(n, m) returns. [..., m], [...] -> [...] (0 when n = 0)."""
    m = top_returns.shape[-1]
    present = jnp.arange(m) < jnp.minimum(visits, m)[..., None]
    w = jnp.where(present, weights, 0.0)
    num = jnp.sum(jnp.where(present, top_returns, 0.0) * w, -1)
    den = jnp.sum(w, -1)
    return jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), 0.0)


def insert_top(top_returns: jax.Array, value: jax.Array) -> jax.Array:
    """Insert a return into a descending [m] top list."""
    allv = jnp.concatenate([top_returns, value[None]])
    return -jnp.sort(-allv)[: top_returns.shape[0]]


def take_node(tree_field: Any, i) -> Any:
    return jax.tree.map(lambda x: x[i], tree_field)
