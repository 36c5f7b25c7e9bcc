"""The jitted VFT search against an independent plain-Python UCT (same rules, same PRNG draws),
against exhaustive search, and against mctx on a bandit."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from search.testing import TabularState, make_tabular_problem, tabular_model
from search.tree import SearchConfig, SearchHParams, SearchRoot
from search.vft import run_search

BRANCHING = 3
HP = dict(c=2.0, d=0.6, d_cs=1.0, d_cd=0.8, cs_level=2, ang=0.2, dist=0.05, thr=1.0, m=3)


# ------------------------------------------------------------------------------------------
# plain-Python reference, written from vft:mcts/{search,nodes,push}.py
# ------------------------------------------------------------------------------------------


def _wrap(a):
    return -((-a + math.pi) % (2 * math.pi) - math.pi)


class RefNode:
    def __init__(self, sid, level, q, push, parent, discount):
        self.sid, self.level, self.q, self.push = sid, level, q, push
        self.parent, self.discount = parent, discount
        self.children = {}  # k -> RefNode, insertion = expansion order
        self.n = 0
        self.results = []
        self.terminal = False
        self.kids = None  # list of (k, sid, q, push, valid) once expanded


class RefProblem:
    def __init__(self, prob):
        self.reward = np.asarray(prob.reward, np.float64)
        self.valid = np.asarray(prob.valid)
        self.start = np.asarray(prob.start_xy_m, np.float64)
        self.angle = np.asarray(prob.angle_rad, np.float64)
        self.n = len(self.reward)

    def push(self, s):
        return (self.start[s], self.angle[s], 0.074)

    def kids(self, s):
        out = []
        for k in range(BRANCHING):
            c = s * BRANCHING + 1 + k
            inside = c < self.n
            cc = min(c, self.n - 1)
            out.append((k, cc, self.reward[cc], self.push(cc), bool(self.valid[cc]) and inside))
        return out


def consecutive(prev, new):
    (ps, pa, pl), (ns, na, _) = prev, new
    end = ps + pl * np.array([math.cos(pa), math.sin(pa)])
    return abs(_wrap(na - pa)) < HP["ang"] and np.linalg.norm(ns - end) < HP["dist"]


def edge(cons, level):
    if cons:
        return HP["d_cs"] if level <= HP["cs_level"] else HP["d_cd"]
    return HP["d"]


def topmean(results):
    top = sorted(results)[-HP["m"]:]
    return sum(top) / min(len(results), HP["m"])


def reference_search(prob: RefProblem, key, root_q, iterations, max_depth, rollout):
    key_root, key_loop = jax.random.split(key)
    root = RefNode(0, 0, root_q, None, None, 1.0)
    root.kids = prob.kids(0)
    root.terminal = root_q >= HP["thr"] or not any(v for *_, v in root.kids)

    def make_child(node, k):
        _, sid, q, push, _ = node.kids[k]
        level = node.level + 1
        cons = node.level > 0 and consecutive(node.push, push)
        child = RefNode(sid, level, q, push, node, edge(cons, level))
        child.terminal = q >= HP["thr"] or level >= max_depth
        node.children[k] = child
        return child

    for i in range(iterations):
        ki = jax.random.fold_in(key_loop, i)
        # --- tree policy
        node, new = root, False
        while True:
            if node.terminal:
                break
            untried = [k for (k, *_, v) in node.kids if v and k not in node.children]
            if untried:
                node, new = make_child(node, untried[0]), True
                break
            ks = list(node.children)  # expansion order == index order
            scores = [
                topmean(node.children[k].results)
                + HP["c"] * math.sqrt(math.log(node.n) / node.children[k].n)
                for k in ks
            ]
            node = node.children[ks[int(np.argmax(scores))]]
        leaf = node
        # --- expansion of the new leaf + roll-out
        best_q, best_v = -math.inf, 0.0
        if new and not leaf.terminal:
            leaf.kids = prob.kids(leaf.sid)
            if not any(v for *_, v in leaf.kids):
                leaf.terminal = True
            cur_sid, cur_push, level, disc = leaf.sid, leaf.push, leaf.level, 1.0
            kids = leaf.kids
            steps = max(max_depth - 1, 1) if rollout == "random" else 1
            for t in range(steps):
                if t > 0:
                    kids = prob.kids(cur_sid)
                valid = [kk for kk in kids if kk[4]]
                if not valid:
                    break
                if rollout == "random":
                    u = float(jax.random.uniform(jax.random.fold_in(ki, 2 * t + 1)))
                    r = min(math.floor(u * len(valid)), len(valid) - 1)
                    pick = valid[r]
                    cons = level > 0 and consecutive(cur_push, pick[3])
                    d = disc * edge(cons, level + 1)
                else:
                    vals = [
                        kk[2] * disc * edge(level > 0 and consecutive(cur_push, kk[3]), level + 1)
                        for kk in valid
                    ]
                    pick = valid[int(np.argmax(vals))]
                    d = disc * edge(level > 0 and consecutive(cur_push, pick[3]), level + 1)
                level += 1
                q = pick[2]
                if q > best_q:
                    best_q, best_v = q, q * d
                cur_sid, cur_push, disc = pick[1], pick[3], d
                if q >= HP["thr"] or level >= max_depth:
                    break
        if best_q == -math.inf:
            value = high = leaf.q
        else:
            value, high = best_v, best_q
        # --- back-propagation (nodes.py:93-107)
        n = leaf
        while n is not None:
            n.n += 1
            if high <= n.q:
                high = n.q
                value = high
            n.results.append(value)
            value = value * n.discount
            n = n.parent

    # --- final action (mcts_main.py:389-446)
    ks = list(root.children)
    if not ks:
        return root, None, False
    best_k = ks[int(np.argmax([max(root.children[k].results) for k in ks]))]
    best = root.children[best_k]
    merged = False
    if best.children:
        gks = list(best.children)
        best_q, best_idx = 0.0, 0
        for idx, gk in enumerate(gks):
            g = best.children[gk]
            q = topmean(g.results)
            if not consecutive(best.push, g.push):
                q *= HP["d"]
            if q > best_q:
                best_q, best_idx = q, idx
        merged = consecutive(best.push, best.children[gks[best_idx]].push)
    return root, best_k, merged


def ref_visits(root):
    out, stack = {}, [root]
    while stack:
        n = stack.pop()
        out[n.sid] = n.n
        stack.extend(n.children.values())
    return out


def jax_visits(tree):
    used = np.asarray(tree.used)
    return {int(s): int(v) for s, v, u in zip(np.asarray(tree.state.id), np.asarray(tree.visits), used) if u}


@functools.cache
def _jitted(iterations, max_depth, rollout):
    cfg = SearchConfig(num_iterations=iterations, max_depth=max_depth, rollout=rollout)
    return jax.jit(functools.partial(run_search, tabular_model(BRANCHING), cfg))


def _root(prob, q):
    return SearchRoot.make(TabularState(jnp.int32(0)), jnp.float32(q))


@pytest.mark.parametrize("rollout", ["random", "none"])
def test_matches_plain_python_uct(rollout):
    """Same visit count for every state, same chosen root child, same merge decision."""
    fn = _jitted(40, 4, rollout)
    hp = SearchHParams.vft()
    for seed in range(6):
        prob = make_tabular_problem(seed, BRANCHING, 4, p_valid=0.8, p_consecutive=0.5)
        key = jax.random.key(100 + seed)
        root_q = 0.05
        out = fn(prob, key, _root(prob, root_q), hp)
        ref_root, ref_k, ref_merged = reference_search(RefProblem(prob), key, root_q, 40, 4, rollout)
        assert jax_visits(out.tree) == ref_visits(ref_root), f"seed {seed}"
        assert int(out.child_index) == ref_k, f"seed {seed}"
        assert bool(out.merged) == ref_merged, f"seed {seed}"
        # top-m returns of the root children agree too
        for k, child in ref_root.children.items():
            j = int(out.tree.children_index[0, k])
            top = sorted(child.results, reverse=True)[:3]
            np.testing.assert_allclose(np.asarray(out.tree.top_returns[j, : len(top)]), top, rtol=1e-5)


def _exhaustive_best(prob: RefProblem, node_sid, level, q, push, max_depth):
    """Max over complete paths below (and including) a node of the VFT-backed-up return at it:
    returns the list of (value, high) pairs over all complete paths."""
    kids = [kk for kk in prob.kids(node_sid) if kk[4]]
    if q >= HP["thr"] or level >= max_depth or not kids:
        return [(q, q)]
    out = []
    for _, sid, cq, cpush, _ in kids:
        cons = level > 0 and consecutive(push, cpush)
        d = edge(cons, level + 1)
        for value, high in _exhaustive_best(prob, sid, level + 1, cq, cpush, max_depth):
            value = value * d
            if high <= q:
                value, high = q, q
            out.append((value, high))
    return out


def test_large_budget_matches_exhaustive_depth3():
    fn = _jitted(400, 3, "random")
    hp = SearchHParams.vft()
    for seed in range(4):
        prob = make_tabular_problem(10 + seed, BRANCHING, 3, p_valid=0.85)
        rp = RefProblem(prob)
        out = fn(prob, jax.random.key(seed), _root(prob, 0.0), hp)
        expect = np.full(BRANCHING, -np.inf)
        for k, sid, q, push, ok in rp.kids(0):
            if ok:
                expect[k] = max(v for v, _ in _exhaustive_best(rp, sid, 1, q, push, 3))
        got = np.asarray(out.root_best)
        np.testing.assert_allclose(got[np.isfinite(expect)], expect[np.isfinite(expect)], rtol=1e-5)
        assert np.all(np.isinf(got[~np.isfinite(expect)]))
        assert int(out.child_index) == int(np.argmax(expect))
        # every reachable state was materialised exactly once
        ids = np.asarray(out.tree.state.id)[np.asarray(out.tree.used)]
        assert len(ids) == len(set(ids.tolist()))


def test_bandit_agrees_with_mctx():
    """Depth-1 bandit: VFT search and mctx's Gumbel MuZero pick the same (best) arm."""
    mctx = pytest.importorskip("mctx")
    prob = make_tabular_problem(3, BRANCHING, 1, p_valid=1.0)
    out = _jitted(30, 1, "random")(prob, jax.random.key(0), _root(prob, 0.0), SearchHParams.vft())
    rewards = prob.reward[1 : 1 + BRANCHING]

    def recurrent_fn(params, key, action, embedding):
        del params, key
        out = mctx.RecurrentFnOutput(
            reward=rewards[action], discount=jnp.zeros_like(rewards[action]),
            prior_logits=jnp.zeros((action.shape[0], BRANCHING)), value=jnp.zeros_like(rewards[action]),
        )
        return out, embedding

    root = mctx.RootFnOutput(prior_logits=jnp.zeros((1, BRANCHING)), value=jnp.zeros(1), embedding=jnp.zeros(1))
    pol = mctx.gumbel_muzero_policy(None, jax.random.key(0), root, recurrent_fn, num_simulations=4,
                                    gumbel_scale=0.0)
    assert int(pol.action[0]) == int(out.child_index) == int(jnp.argmax(rewards))
