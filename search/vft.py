"""VFT's Monte-Carlo tree search (vft:mcts/{search,nodes,push}.py) as one jittable function.

One iteration = select (UCT over mean-top-m returns) -> materialise the first untried legal child
of the selected node -> expand it (its K children predicted at once; with
``SearchConfig.lazy_expand`` only once the selection reaches it, as VFT does) -> roll out (random
legal pushes to the depth limit, or "none": best discounted child reward) -> back up (VFT's max rule).
``run_search`` is written for one tree; ``search_batch`` vmaps it over B episodes (and optionally
over hyperparameters). All float hyperparameters are traced (``SearchHParams``); shapes and code
paths are static (``SearchConfig``).

PRNG use (reproduced by tests/test_search_reference.py): ``key_root, key_loop = split(key)``;
iteration i uses ``ki = fold_in(key_loop, i)``; its expansion/roll-out step t calls the model with
``fold_in(ki, 2t)`` and draws the roll-out choice from ``uniform(fold_in(ki, 2t + 1))``.

``SearchConfig.score_children="visited"`` (rollout "random" only): expansions call
``model.propose`` (no rewards) and ``model.score`` is called on a child only when its reward is
read: when it becomes a node (``_add_node``) and when a roll-out step picks it. The keys and every
choice are the same as with "all" (``random_valid`` reads only validity), so both give the same
search; ``children_reward`` holds 0 for children never scored.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from mjx_clutter.types import PushAction
from search.guard import when, when_each
from search.tree import (
    NO_NODE,
    ROOT,
    Expansion,
    SearchConfig,
    SearchHParams,
    SearchModel,
    SearchRoot,
    Tree,
    edge_discount,
    init_tree,
    insert_top,
    is_consecutive,
    random_valid,
    take_node,
    top_value,
)


@struct.dataclass
class SearchOutput:
    """Result of one search (a batch adds a leading B axis).

    action:       PushAction [] to execute (merged with a consecutive grandchild if chosen)
    valid:        [] bool, False if the root had no legal push (then ``action`` is meaningless)
    child_index:  [] int32, chosen root child k (index into the K candidates of the root)
    merged:       [] bool, the action is best child + its consecutive grandchild merged
    value:        [] f32, best single return of the chosen child
    root_visits:  [K] int32, visits of each root child (0 = never expanded)
    root_values:  [K] f32, weighted top-m value of each root child
    root_best:    [K] f32, best single return of each root child (-inf if unvisited)
    tree:         the final Tree
    reward:       [] f32, the reward of the state the action leads to in the tree (the chosen child's,
                  or its merged grandchild's)
    """

    action: PushAction
    valid: jax.Array
    child_index: jax.Array
    merged: jax.Array
    value: jax.Array
    root_visits: jax.Array
    root_values: jax.Array
    root_best: jax.Array
    tree: Tree
    reward: jax.Array


# --------------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------------


def _mset(x, idx, val, pred):
    """x.at[idx].set(val) where pred, for arrays or pytrees."""
    return jax.tree.map(lambda a, v: a.at[idx].set(jnp.where(pred, v, a[idx])), x, val)


def _first_true(mask):
    return jnp.argmax(mask).astype(jnp.int32)


def _lazy(config: SearchConfig) -> bool:
    return config.score_children == "visited"


def _expand_fn(model: SearchModel, config: SearchConfig):
    """model.expand ("all") or model.propose ("visited": children without rewards)."""
    return model.propose if _lazy(config) else model.expand


def _check_config(model: SearchModel, config: SearchConfig) -> None:
    if config.score_children not in ("all", "visited"):
        raise ValueError(
            f"SearchConfig.score_children must be 'all' or 'visited', got {config.score_children!r}"
        )
    if _lazy(config):
        if config.rollout != "random":
            raise ValueError(
                "SearchConfig(score_children='visited') needs rollout='random' (rollout "
                f"{config.rollout!r} reads the reward of every child); use score_children='all'"
            )
        if model.propose is None or model.score is None:
            raise ValueError(
                "SearchConfig(score_children='visited') needs a SearchModel with propose and score "
                "(this one has only expand); use score_children='all'"
            )
    if config.batch_scores and not _lazy(config):
        raise ValueError("SearchConfig(batch_scores=True) needs score_children='visited' (with 'all' the "
                         "expansions score every child themselves)")
    if config.dense_parts < 0:
        raise ValueError(f"SearchConfig.dense_parts must be >= 0, got {config.dense_parts}")
    if config.rollout_candidates < 0:
        raise ValueError(f"SearchConfig.rollout_candidates must be >= 0, got {config.rollout_candidates}")
    if config.rollout_candidates > 0:
        if not _lazy(config):
            raise ValueError("SearchConfig(rollout_candidates=m > 0) needs score_children='visited' "
                             "(with 'all' every roll-out step scores its K children anyway)")
        if model.pick is None:
            raise ValueError("SearchConfig(rollout_candidates=m > 0) needs a SearchModel with pick "
                             "(search.tree.pick_from_propose(propose) is the exact, slower one)")
    if config.lazy_expand and (config.rollout_candidates < 1 or config.max_depth < 2):
        raise ValueError("SearchConfig(lazy_expand=True) needs rollout_candidates = m > 0 (a new node's "
                         f"roll-out then starts with model.pick) and max_depth >= 2; got m = "
                         f"{config.rollout_candidates}, max_depth = {config.max_depth}")


def _maybe_expand(fn, params, key, state, push, pred, parts: int = 0):
    """fn (model.expand or model.propose) where needed (``guard.when``: skipped when the predicate
    is unbatched, selected without broadcasting the parameters, or with ``parts`` computed for
    the episodes that need it only, when it is batched)."""
    return when(pred, fn, params, key, state, push, jnp.asarray(True), parts=parts)


def _maybe_score(model: SearchModel, params, state, pred, parts: int = 0):
    """model.score(params, state) where needed, 0 elsewhere (``guard.when``)."""
    return when(pred, model.score, params, state, parts=parts)


# --------------------------------------------------------------------------------------------
# selection
# --------------------------------------------------------------------------------------------


def uct_scores(tree: Tree, node: jax.Array, hp: SearchHParams) -> jax.Array:
    """[K] UCT score of node's children: top_value + C sqrt(ln N / n); -inf if not a node."""
    ci = tree.children_index[node]
    visited = tree.children_valid[node] & (ci >= 0)
    cs = jnp.maximum(ci, 0)
    n_c = jnp.maximum(tree.visits[cs], 1).astype(jnp.float32)
    n_p = jnp.maximum(tree.visits[node], 1).astype(jnp.float32)
    value = top_value(tree.top_returns[cs], tree.visits[cs], hp.top_weights)
    score = value + hp.c_uct * jnp.sqrt(jnp.log(n_p) / n_c)
    return jnp.where(visited, score, -jnp.inf)


def _select(tree: Tree, hp: SearchHParams):
    """Walk from the root. Returns (node, k, new): new = expand child k of node; otherwise node is
    a terminal leaf (k = -1)."""

    def cond(c):
        return ~c[3]

    def body(c):
        node, _, _, _ = c
        term = tree.terminal[node]
        untried = tree.children_valid[node] & (tree.children_index[node] == NO_NODE)
        has_untried = jnp.any(untried)
        scores = uct_scores(tree, node, hp)
        k_uct = jnp.argmax(scores).astype(jnp.int32)
        stuck = ~jnp.any(jnp.isfinite(scores))
        stop = term | has_untried | stuck
        new = ~term & has_untried
        k = jnp.where(new, _first_true(untried), jnp.int32(-1))
        nxt = jnp.where(stop, node, tree.children_index[node, k_uct])
        return nxt, k, new, stop

    init = (jnp.int32(ROOT), jnp.int32(-1), jnp.asarray(False), jnp.asarray(False))
    node, k, new, _ = jax.lax.while_loop(cond, body, init)
    return node, k, new


# --------------------------------------------------------------------------------------------
# one iteration
# --------------------------------------------------------------------------------------------


def _add_node(tree: Tree, node, k, j, new, hp: SearchHParams, config: SearchConfig, model=None,
              params=None) -> Tree:
    """Make child k of node the node j (masked by new). score_children "visited": its reward is
    ``model.score`` of its state (also cached in children_reward); "all": the cached one."""
    kk = jnp.maximum(k, 0)
    a = take_node(tree.children_action, (node, kk))
    if _lazy(config):
        reward = _maybe_score(model, params, take_node(tree.children_state, (node, kk)), new, config.dense_parts)
        reward = reward.astype(jnp.float32)
        tree = tree.replace(children_reward=_mset(tree.children_reward, (node, kk), reward, new))
    else:
        reward = tree.children_reward[node, kk]
    depth = tree.depth[node] + 1
    cons = (tree.depth[node] > 0) & tree.in_push_valid[node] & is_consecutive(
        take_node(tree.in_push, node), a, hp
    )
    terminal = tree.children_terminal[node, kk] | (reward >= hp.terminal_q) | (depth >= config.max_depth)
    return tree.replace(
        state=_mset(tree.state, j, take_node(tree.children_state, (node, kk)), new),
        parent=_mset(tree.parent, j, node, new),
        action_index=_mset(tree.action_index, j, kk, new),
        depth=_mset(tree.depth, j, depth, new),
        reward=_mset(tree.reward, j, reward, new),
        discount=_mset(tree.discount, j, edge_discount(cons, depth, hp), new),
        in_push=_mset(tree.in_push, j, a, new),
        in_push_valid=_mset(tree.in_push_valid, j, jnp.asarray(True), new),
        terminal=_mset(tree.terminal, j, terminal, new),
        used=_mset(tree.used, j, jnp.asarray(True), new),
        children_index=_mset(tree.children_index, (node, kk), j, new),
    )


def _write_expansion(tree: Tree, j, exp: Expansion, pred) -> Tree:
    return tree.replace(
        expanded=_mset(tree.expanded, j, jnp.asarray(True), pred),
        terminal=_mset(tree.terminal, j, tree.terminal[j] | ~jnp.any(exp.valid), pred),
        children_action=_mset(tree.children_action, j, exp.actions, pred),
        children_state=_mset(tree.children_state, j, exp.states, pred),
        children_reward=_mset(tree.children_reward, j, exp.reward.astype(jnp.float32), pred),
        children_valid=_mset(tree.children_valid, j, exp.valid.astype(bool), pred),
        children_terminal=_mset(tree.children_terminal, j, exp.terminal.astype(bool), pred),
    )


@struct.dataclass
class _LeafCarry:
    tree: Any
    state: Any  # current roll-out state
    push: Any  # push that led to it
    level: Any
    disc: Any  # accumulated discount from the leaf
    done: Any
    best_q: Any  # best raw reward seen on the roll-out
    best_v: Any  # its discounted value

    def moved(self, tree, state, push, level, disc, q, alive, terminal, hp, config: SearchConfig) -> _LeafCarry:
        """The carry after a roll-out step moved to ``state`` (via ``push``, reward q, discount
        disc accumulated from the leaf); alive = the step had a legal child."""
        improve = alive & (q > self.best_q)
        term = terminal | (q >= hp.terminal_q) | (level >= config.max_depth)
        return _LeafCarry(
            tree=tree, state=state, push=push, level=level, disc=disc, done=self.done | ~alive | term,
            best_q=jnp.where(improve, q, self.best_q), best_v=jnp.where(improve, q * disc, self.best_v),
        )


@struct.dataclass
class _Step:
    """Where one roll-out step moved, before its score is read."""

    state: Any  # the state it moved to
    push: Any  # the push that led there
    alive: Any  # it had a legal child (and ran)
    terminal: Any  # model-side terminal flag of that child
    level: Any
    disc: Any  # discount accumulated from the leaf


def _expand_step(expand, params, key, t, state, push, level, disc, running, hp, config: SearchConfig):
    """Roll-out step t: expand ``state`` (if running), choose a child. -> (Expansion, k, _Step)."""
    exp = _maybe_expand(expand, params, jax.random.fold_in(key, 2 * t), state, push, running, config.dense_parts)
    valid = exp.valid & running
    cons_all = (level > 0) & is_consecutive(push, exp.actions, hp)  # [K]
    level = level + 1
    disc_all = disc * edge_discount(cons_all, level, hp)  # [K]
    if config.rollout == "random":
        kc = random_valid(jax.random.fold_in(key, 2 * t + 1), valid)
    elif config.rollout == "none":
        kc = jnp.argmax(jnp.where(valid, exp.reward * disc_all, -jnp.inf)).astype(jnp.int32)
    else:
        raise ValueError(f"SearchConfig.rollout must be 'random' or 'none', got {config.rollout!r}")
    return exp, kc, _Step(state=take_node(exp.states, kc), push=take_node(exp.actions, kc), alive=jnp.any(valid),
                          terminal=exp.terminal[kc], level=level, disc=disc_all[kc])


def _pick_step(model, params, key, t, m, state, push, level, disc, running, hp, parts: int = 0) -> _Step:
    """Roll-out step t >= 1 by ``model.pick`` of m candidates at a time (skipped unless running)."""
    args = (params, jax.random.fold_in(key, 2 * t), jax.random.fold_in(key, 2 * t + 1), state, push,
            jnp.asarray(True))
    # with parts, the episodes that are not running are not computed at all, so their pick need not stop early
    live = jnp.asarray(True) if parts else running
    pk = when(running, functools.partial(model.pick, m=m, live=live), *args, parts=parts)
    cons = (level > 0) & is_consecutive(push, pk.action, hp)
    level = level + 1
    return _Step(state=pk.state, push=pk.action, alive=pk.alive & running, terminal=pk.terminal, level=level,
                 disc=disc * edge_discount(cons, level, hp))


def _evaluate_leaf(model, params, key, tree: Tree, leaf, new, hp, config: SearchConfig):
    """Expand a new leaf (writing its children into the tree) and estimate its return.

    Returns (tree, value, high): value = discounted return, high = the raw reward it came from.
    score_children "visited": only the child each roll-out step picks is scored.
    """
    need = new & ~tree.terminal[leaf]
    n_steps = max(config.max_depth - 1, 1) if config.rollout == "random" else 1
    expand = _expand_fn(model, config)

    def step(t, c: _LeafCarry) -> _LeafCarry:
        exp, kc, s = _expand_step(expand, params, key, t, c.state, c.push, c.level, c.disc, ~c.done, hp, config)
        first = (t == 0) & ~c.done
        tree = _write_expansion(c.tree, leaf, exp, first)
        if _lazy(config):
            # the one reward this step reads; if no child is legal (alive False) nothing reads it
            q = _maybe_score(model, params, s.state, s.alive, config.dense_parts)
            tree = tree.replace(children_reward=_mset(
                tree.children_reward, (leaf, kc), q.astype(jnp.float32), first & s.alive
            ))
        else:
            q = exp.reward[kc]
        return c.moved(tree, s.state, s.push, s.level, s.disc, q, s.alive, s.terminal, hp, config)

    c0 = _LeafCarry(
        tree=tree,
        state=take_node(tree.state, leaf),
        push=take_node(tree.in_push, leaf),
        level=tree.depth[leaf],
        disc=jnp.float32(1.0),
        done=~need,
        best_q=jnp.float32(-jnp.inf),
        best_v=jnp.float32(0.0),
    )
    m = config.rollout_candidates

    def pick_step(t, c: _LeafCarry) -> _LeafCarry:
        """A roll-out step after the first: one legal child from model.pick, scored alone."""
        s = _pick_step(model, params, key, t, m, c.state, c.push, c.level, c.disc, ~c.done, hp, config.dense_parts)
        q = _maybe_score(model, params, s.state, s.alive, config.dense_parts)
        return c.moved(c.tree, s.state, s.push, s.level, s.disc, q, s.alive, s.terminal, hp, config)

    if config.lazy_expand:  # the leaf's children wait for the selection; its roll-out starts with a pick
        s = _pick_step(model, params, key, 0, m, c0.state, c0.push, c0.level, c0.disc, ~c0.done, hp,
                       config.dense_parts)
        q = _maybe_score(model, params, s.state, s.alive, config.dense_parts)
        tree = c0.tree.replace(terminal=_mset(c0.tree.terminal, leaf, ~s.alive, need))  # no legal child
        c = c0.moved(tree, s.state, s.push, s.level, s.disc, q, s.alive, s.terminal, hp, config)
        c = jax.lax.fori_loop(1, n_steps, pick_step, c)
    elif m > 0 and n_steps > 1:
        c = step(0, c0)  # the leaf's own children enter the tree: all K proposed
        c = jax.lax.fori_loop(1, n_steps, pick_step, c)
    else:
        c = jax.lax.fori_loop(0, n_steps, step, c0)
    q_leaf = c.tree.reward[leaf]
    has = jnp.isfinite(c.best_q)
    return c.tree, jnp.where(has, c.best_v, q_leaf), jnp.where(has, c.best_q, q_leaf)


def _backup(tree: Tree, leaf, value, high, hp: SearchHParams, config: SearchConfig) -> Tree:
    """VFT back-propagation: at each node on the path, if the carried raw reward ``high`` <= the
    node's reward, restart from the node's reward; record the value; multiply by the edge factor.
    ``backup="max"``: value = max(value, node reward) instead."""

    def body(_, c):
        tree, n, value, high = c
        ok = n >= 0
        nn = jnp.maximum(n, 0)
        q = tree.reward[nn]
        if config.backup == "vft":
            reset = high <= q
            high = jnp.where(reset, q, high)
            value = jnp.where(reset, q, value)
        elif config.backup == "max":
            value = jnp.maximum(value, q)
        else:
            raise ValueError(f"SearchConfig.backup must be 'vft' or 'max', got {config.backup!r}")
        tree = tree.replace(
            visits=tree.visits.at[nn].add(ok.astype(jnp.int32)),
            top_returns=_mset(tree.top_returns, nn, insert_top(tree.top_returns[nn], value), ok),
        )
        return tree, jnp.where(ok, tree.parent[nn], NO_NODE), value * tree.discount[nn], high

    tree, _, _, _ = jax.lax.fori_loop(0, config.max_depth + 1, body, (tree, leaf, value, high))
    return tree


def _propose_selected(model, params, key_loop, tree: Tree, node, k, new, config: SearchConfig):
    """lazy_expand: if the selection stopped on a node without children (not yet proposed, not
    terminal), propose its K children now with the key its creation used (iteration node - 1's
    first step, as an eager expansion) and make its first legal child the new one.
    -> (tree, k, new)."""
    fresh = ~tree.expanded[node] & ~tree.terminal[node]
    key = jax.random.fold_in(jax.random.fold_in(key_loop, jnp.maximum(node - 1, 0)), 0)
    exp = _maybe_expand(model.propose, params, key, take_node(tree.state, node), take_node(tree.in_push, node),
                        fresh, config.dense_parts)
    tree = _write_expansion(tree, node, exp, fresh)
    untried = tree.children_valid[node] & (tree.children_index[node] == NO_NODE)
    opens = fresh & jnp.any(untried)  # else it had no legal child: now terminal, a terminal leaf here
    return tree, jnp.where(opens, _first_true(untried), k), new | opens


def _iteration(model, params, key, i, tree: Tree, hp, config: SearchConfig, key_loop) -> Tree:
    """Iteration i (key = fold_in(key_loop, i)): select, add a node, evaluate it, back up."""
    node, k, new = _select(tree, hp)
    if config.lazy_expand:
        tree, k, new = _propose_selected(model, params, key_loop, tree, node, k, new, config)
    j = (i + 1).astype(jnp.int32)
    if config.batch_scores:
        tree, leaf, value, high = _add_and_evaluate_batched(model, params, key, tree, node, k, j, new, hp, config)
        return _backup(tree, leaf, value, high, hp, config)
    tree = _add_node(tree, node, k, j, new, hp, config, model, params)
    leaf = jnp.where(new, j, node)
    tree, value, high = _evaluate_leaf(model, params, key, tree, leaf, new, hp, config)
    return _backup(tree, leaf, value, high, hp, config)


def _add_and_evaluate_batched(model, params, key, tree: Tree, node, k, j, new, hp, config: SearchConfig):
    """``_add_node`` + ``_evaluate_leaf`` with one ``model.score`` call for the new node and every
    roll-out step (``SearchConfig.batch_scores``): the same tree, value and high.

    The roll-out's draws (keys, legal children, picks) never read a score: a score only ends the
    roll-out (reward >= terminal_q) or, for the new node, prevents it. So the steps run first,
    stopping only where no legal child is left, the states are scored at once, and the stops are
    applied afterwards in order.
    """
    kk = jnp.maximum(k, 0)
    # the new node without its reward (written below, once scored)
    tree = _add_node(tree, node, k, j, new, hp, dataclasses.replace(config, score_children="all"))
    leaf = jnp.where(new, j, node)
    node_state = take_node(tree.children_state, (node, kk))
    # terminal but for the reward (_add_node read a cached, possibly unscored, one)
    term_j = tree.children_terminal[node, kk] | (tree.depth[j] >= config.max_depth)
    may_roll = new & ~term_j
    n_steps = max(config.max_depth - 1, 1)
    expand = _expand_fn(model, config)
    m = config.rollout_candidates

    leaf_state, leaf_push = take_node(tree.state, leaf), take_node(tree.in_push, leaf)
    if config.lazy_expand:  # the leaf's children wait for the selection; its roll-out starts with a pick
        exp, kc0 = None, None
        step0 = _pick_step(model, params, key, 0, m, leaf_state, leaf_push, tree.depth[leaf], jnp.float32(1.0),
                           may_roll, hp, config.dense_parts)
    else:
        exp, kc0, step0 = _expand_step(expand, params, key, 0, leaf_state, leaf_push, tree.depth[leaf],
                                       jnp.float32(1.0), may_roll, hp, config)
    steps = [step0]
    running = step0.alive & ~step0.terminal & (step0.level < config.max_depth)
    for t in range(1, n_steps):  # no score-based stops yet: those are applied below
        prev = steps[-1]
        if m > 0:
            nxt = _pick_step(model, params, key, t, m, prev.state, prev.push, prev.level, prev.disc, running, hp,
                             config.dense_parts)
        else:
            nxt = _expand_step(expand, params, key, t, prev.state, prev.push, prev.level, prev.disc, running, hp,
                               config)[2]
        steps.append(nxt)
        running = running & nxt.alive & ~nxt.terminal & (nxt.level < config.max_depth)

    # one score call: the new node's state and each step's
    states = jax.tree.map(lambda *xs: jnp.stack(xs), node_state, *[s.state for s in steps])
    wanted = jnp.stack([new] + [s.alive for s in steps])
    q = when_each(wanted, model.score, params, states, config.dense_parts).astype(jnp.float32)

    # the new node's reward, and whether its roll-out runs at all
    reward = q[0]
    tree = tree.replace(
        children_reward=_mset(tree.children_reward, (node, kk), reward, new),
        reward=_mset(tree.reward, j, reward, new),
        terminal=_mset(tree.terminal, j, term_j | (reward >= hp.terminal_q), new),
    )
    need = new & ~tree.terminal[leaf]
    if config.lazy_expand:  # no legal child: terminal, as _write_expansion marks it
        tree = tree.replace(terminal=_mset(tree.terminal, leaf, ~step0.alive, need))
    else:
        tree = _write_expansion(tree, leaf, exp, need)
        tree = tree.replace(children_reward=_mset(tree.children_reward, (leaf, kc0), q[1], need & step0.alive))
    # the stops, in order: as _LeafCarry.moved
    done = ~need
    best_q, best_v = jnp.float32(-jnp.inf), jnp.float32(0.0)
    for t, s in enumerate(steps):
        alive = s.alive & ~done
        qt = q[t + 1]
        improve = alive & (qt > best_q)
        best_q, best_v = jnp.where(improve, qt, best_q), jnp.where(improve, qt * s.disc, best_v)
        done = done | ~alive | s.terminal | (qt >= hp.terminal_q) | (s.level >= config.max_depth)
    q_leaf = tree.reward[leaf]
    has = jnp.isfinite(best_q)
    return tree, leaf, jnp.where(has, best_v, q_leaf), jnp.where(has, best_q, q_leaf)


# --------------------------------------------------------------------------------------------
# final action (vft:mcts_main.py:389-446)
# --------------------------------------------------------------------------------------------


def final_action(tree: Tree, hp: SearchHParams) -> SearchOutput:
    """Root child with the best single return; merged with its best grandchild if consecutive."""
    ci = tree.children_index[ROOT]
    cs = jnp.maximum(ci, 0)
    valid_root = tree.children_valid[ROOT]
    visited = valid_root & (ci >= 0)
    best_single = jnp.where(visited, tree.top_returns[cs, 0], -jnp.inf)
    values = jnp.where(visited, top_value(tree.top_returns[cs], tree.visits[cs], hp.top_weights), 0.0)
    kb = jnp.where(jnp.any(visited), jnp.argmax(best_single), _first_true(valid_root)).astype(jnp.int32)
    best_push = take_node(tree.children_action, (ROOT, kb))
    b = ci[kb]
    bs = jnp.maximum(b, 0)

    # grandchildren: mean top-m, x discount unless consecutive; strict > 0 scan as VFT
    gci = tree.children_index[bs]
    gcs = jnp.maximum(gci, 0)
    gvis = (b >= 0) & tree.children_valid[bs] & (gci >= 0)
    g_actions = take_node(tree.children_action, bs)
    g_cons = is_consecutive(best_push, g_actions, hp)  # best is at level 1 > 0
    gq = top_value(tree.top_returns[gcs], tree.visits[gcs], hp.top_weights)
    gq = jnp.where(g_cons, gq, gq * hp.discount)
    gscore = jnp.where(gvis, gq, -jnp.inf)
    kg = jnp.where(jnp.any(gvis & (gq > 0)), jnp.argmax(gscore), _first_true(gvis)).astype(jnp.int32)
    merged = jnp.any(gvis) & g_cons[kg] & jnp.asarray(hp.merge_consecutive)
    g_push = take_node(g_actions, kg)
    delta = g_push.end_xy_m - best_push.start_xy_m
    length = jnp.linalg.norm(delta)
    action = PushAction(
        start_xy_m=best_push.start_xy_m,
        angle_rad=jnp.where(merged, jnp.arctan2(delta[1], delta[0]), best_push.angle_rad),
        length_m=jnp.where(merged, length, best_push.length_m),
        z_m=best_push.z_m,
    )
    return SearchOutput(
        action=action,
        valid=jnp.any(valid_root),
        child_index=kb,
        merged=merged,
        value=jnp.where(jnp.any(visited), best_single[kb], 0.0),
        root_visits=jnp.where(visited, tree.visits[cs], 0),
        root_values=values,
        root_best=best_single,
        tree=tree,
        reward=jnp.where(merged, tree.children_reward[bs, kg], tree.children_reward[ROOT, kb]),
    )


# --------------------------------------------------------------------------------------------
# public entry points
# --------------------------------------------------------------------------------------------


def run_search(
    model: SearchModel,
    config: SearchConfig,
    params: Any,
    key: jax.Array,
    root: SearchRoot,
    hp: SearchHParams,
) -> SearchOutput:
    """One VFT search (jit with ``model`` and ``config`` bound, e.g. functools.partial).

    Cost: 1 root expansion + per iteration 1 expansion (rollout "none") or up to max_depth - 1
    expansions (rollout "random"), each expansion = one transition call + one reward call on K.
    ``config.score_children="visited"``: the expansions make no reward call (``model.propose``);
    instead per iteration up to max_depth calls of ``model.score`` on one state (the new node and
    each roll-out step's pick). ``config.lazy_expand``: an iteration proposes K children only
    where the selection stops on a node not yet proposed. Under vmap every call executes unless
    ``config.dense_parts``.
    """
    _check_config(model, config)
    if hp.top_weights is None or hp.top_weights.shape[-1] != config.top_m:
        raise ValueError(
            f"SearchHParams.top_weights must have shape [{config.top_m}] (SearchConfig.top_m); "
            "build hyperparameters with SearchHParams.vft(top_m=...)"
        )
    key_root, key_loop = jax.random.split(key)
    root_exp = _expand_fn(model, config)(params, key_root, root.state, root.prev_push, root.prev_valid)
    tree = init_tree(root, root_exp, config, hp)

    def body(i, tree):
        return _iteration(model, params, jax.random.fold_in(key_loop, i), i, tree, hp, config, key_loop)

    tree = jax.lax.fori_loop(0, config.num_iterations, body, tree)
    return final_action(tree, hp)


def search_batch(
    model: SearchModel,
    config: SearchConfig,
    params: Any,
    keys: jax.Array,
    roots: SearchRoot,
    hp: SearchHParams,
    hp_batched: bool = False,
) -> SearchOutput:
    """B independent searches: keys [B], roots with leading [B]; hp shared or with leading [B]."""
    fn = functools.partial(run_search, model, config)
    return jax.vmap(fn, in_axes=(None, 0, 0, 0 if hp_batched else None))(params, keys, roots, hp)
