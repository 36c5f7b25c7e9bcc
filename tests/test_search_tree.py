"""Behaviour of the jitted VFT tree search on stub problems (tabular MDPs)."""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np

from mjx_clutter.types import PushAction
from search.testing import TabularProblem, TabularState, make_tabular_problem, tabular_model
from search.tree import Expansion, SearchConfig, SearchHParams, SearchModel, SearchRoot, bytes_per_node
from search.vft import run_search, search_batch

K = 3
CFG = SearchConfig(num_iterations=40, max_depth=4)
MODEL = tabular_model(K)


def _root(q=0.0, n=None):
    if n is None:
        return SearchRoot.make(TabularState(jnp.int32(0)), jnp.float32(q))
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), _root(q))


@functools.cache
def _fn(cfg=CFG):
    return jax.jit(functools.partial(run_search, MODEL, cfg))


def _chain_problem(depth=3) -> TabularProblem:
    """Rewards are low everywhere except one deep state: root -> child 2 -> its child 0 -> child 1."""
    prob = make_tabular_problem(0, K, depth, p_valid=1.0, p_consecutive=0.0, reward_scale=0.2)
    s1 = 0 * K + 1 + 2
    s2 = s1 * K + 1 + 0
    s3 = s2 * K + 1 + 1
    return prob.replace(reward=prob.reward.at[s3].set(0.95))


def test_finds_known_optimum():
    prob = _chain_problem(3)
    cfg = SearchConfig(num_iterations=80, max_depth=3)
    out = _fn(cfg)(prob, jax.random.key(0), _root(), SearchHParams.vft())
    assert bool(out.valid)
    assert int(out.child_index) == 2
    # the optimum's return is 0.95 discounted twice by 0.6 (pushes are not consecutive)
    np.testing.assert_allclose(float(out.value), 0.95 * 0.6 * 0.6, rtol=1e-5)
    assert not bool(out.merged)
    # the state the action leads to is the chosen child: its own (low) reward, not the deep optimum's
    np.testing.assert_allclose(float(out.reward), float(prob.reward[0 * K + 1 + 2]), rtol=1e-6)


def test_terminal_threshold_stops_descent():
    """A child with reward >= terminal_q is terminal: it is never expanded."""
    prob = make_tabular_problem(1, K, 4, p_valid=1.0)
    prob = prob.replace(reward=prob.reward.at[1].set(1.2))
    out = _fn()(prob, jax.random.key(0), _root(), SearchHParams.vft())
    tree = out.tree
    j = int(tree.children_index[0, 0])
    assert bool(tree.terminal[j]) and not bool(tree.expanded[j])
    assert np.all(np.asarray(tree.children_index[j]) == -1)
    assert int(out.child_index) == 0  # its single return 1.2 is the best possible


def test_batch_rows_are_independent():
    """Rows with different problems (different validity, depths) equal their unbatched runs."""
    probs = [make_tabular_problem(s, K, 4, p_valid=pv) for s, pv in [(0, 0.9), (1, 0.5), (2, 0.7)]]
    batched = jax.tree.map(lambda *x: jnp.stack(x), *probs)
    keys = jax.random.split(jax.random.key(7), 3)
    roots = _root(0.1, 3)
    hp = SearchHParams.vft()
    fn = jax.jit(jax.vmap(functools.partial(run_search, MODEL, CFG), in_axes=(0, 0, 0, None)))
    out_b = fn(batched, keys, roots, hp)
    for b in range(3):
        out = _fn()(probs[b], keys[b], _root(0.1), hp)
        chex.assert_trees_all_equal(jax.tree.map(lambda x: x[b], out_b), out)
    depths = [int(np.asarray(out_b.tree.depth[b]).max()) for b in range(3)]
    assert len(set(depths)) > 1 or len({int(out_b.tree.used[b].sum()) for b in range(3)}) > 1


def test_invalid_children_never_chosen():
    """Invalid children carry a huge reward: if the search ever walked, rolled out into or chose
    one, a return above 1 would appear."""

    def expand(problem, key, state, prev_push, prev_valid):
        e = MODEL.expand(problem, key, state, prev_push, prev_valid)
        return e.replace(reward=jnp.where(e.valid, e.reward, 50.0))

    model = SearchModel(expand=expand)
    fn = jax.jit(functools.partial(run_search, model, CFG))
    for seed in range(5):
        prob = make_tabular_problem(seed, K, 4, p_valid=0.5)
        out = fn(prob, jax.random.key(seed), _root(), SearchHParams.vft())
        tree = out.tree
        used = np.asarray(tree.used)
        ids = np.asarray(tree.state.id)[used][1:]
        assert np.all(np.asarray(prob.valid)[ids])
        top = np.asarray(tree.top_returns)[used]
        assert np.all(top[np.isfinite(top)] <= 1.0)
        if bool(out.valid):
            assert bool(tree.children_valid[0, int(out.child_index)])


def test_no_valid_root_child():
    prob = make_tabular_problem(0, K, 4)
    prob = prob.replace(valid=prob.valid.at[1 : 1 + K].set(False))
    out = _fn()(prob, jax.random.key(0), _root(), SearchHParams.vft())
    assert not bool(out.valid)
    assert int(out.tree.used.sum()) == 1


def test_no_retrace_and_traced_hparams_change_behaviour():
    def plan(params, key, root, hp):
        return run_search(MODEL, CFG, params, key, root, hp)

    fn = jax.jit(chex.assert_max_traces(plan, n=1))
    prob = make_tabular_problem(4, K, 4, p_valid=1.0)
    outs = []
    for i, hp in enumerate(
        [SearchHParams.vft(), SearchHParams.vft(c_uct=0.0), SearchHParams.vft(c_uct=50.0),
         SearchHParams.vft(terminal_q=0.0), SearchHParams.vft(top_weights=jnp.array([1.0, 0.0, 0.0]))]
    ):
        outs.append(fn(prob, jax.random.key(i % 2), _root(0.01), hp))
    visits = [np.asarray(o.root_visits) for o in outs]
    assert not np.array_equal(visits[1], visits[2])  # exploration constant matters
    assert np.ptp(visits[2]) <= 2  # huge C -> nearly uniform visits
    assert int(outs[3].tree.used.sum()) == 1  # terminal_q = 0: root terminal at once
    chex.clear_trace_counter()


def test_hparam_sweep_is_one_vmap():
    """A sweep over C and the discount as one compiled program equals the separate runs."""
    prob = make_tabular_problem(5, K, 4, p_valid=0.9)
    cs = jnp.array([0.5, 2.0, 8.0])
    hps = jax.vmap(lambda c: SearchHParams.vft(c_uct=c, discount=0.5))(cs)
    keys = jnp.stack([jax.random.key(3)] * 3)
    out = jax.jit(functools.partial(search_batch, MODEL, CFG, hp_batched=True))(prob, keys, _root(0.1, 3), hps)
    for i, c in enumerate(cs):
        single = _fn()(prob, jax.random.key(3), _root(0.1), SearchHParams.vft(c_uct=c, discount=0.5))
        np.testing.assert_array_equal(np.asarray(out.root_visits[i]), np.asarray(single.root_visits))


def test_merged_consecutive_push():
    """Best child followed by a consecutive grandchild is executed as one push start -> end."""
    prob = make_tabular_problem(0, K, 2, p_valid=1.0, p_consecutive=0.0, reward_scale=0.1)
    a = PushAction.make(jnp.array([0.45, 0.0]), 0.0)
    g_start = a.end_xy_m + jnp.array([0.01, 0.0])
    s1, s2 = 1, 1 * K + 1  # root child 0, its child 0
    prob = prob.replace(
        start_xy_m=prob.start_xy_m.at[s1].set(a.start_xy_m).at[s2].set(g_start),
        angle_rad=prob.angle_rad.at[s1].set(0.0).at[s2].set(0.05),
        reward=prob.reward.at[s2].set(0.9),
    )
    cfg = SearchConfig(num_iterations=30, max_depth=2)
    fn = _fn(cfg)
    out = fn(prob, jax.random.key(0), _root(), SearchHParams.vft())
    assert int(out.child_index) == 0 and bool(out.merged)
    g = PushAction.make(g_start, 0.05)
    np.testing.assert_allclose(np.asarray(out.action.end_xy_m), np.asarray(g.end_xy_m), atol=1e-6)
    np.testing.assert_allclose(np.asarray(out.action.start_xy_m), np.asarray(a.start_xy_m), atol=1e-6)
    # consecutive at level 2 is not discounted: the child's best return is the grandchild's 0.9
    np.testing.assert_allclose(float(out.value), 0.9, rtol=1e-6)
    np.testing.assert_allclose(float(out.reward), 0.9, rtol=1e-6)  # the merged push ends in the grandchild
    off = fn(prob, jax.random.key(0), _root(), SearchHParams.vft(merge_consecutive=False))
    assert not bool(off.merged)
    np.testing.assert_allclose(float(off.reward), float(prob.reward[s1]), rtol=1e-6)
    np.testing.assert_allclose(float(off.action.length_m), 0.074, rtol=1e-6)


def test_expansion_count_and_memory():
    """rollout='none' calls expand once per iteration (+ root); memory per node is reported."""
    calls = []

    def expand(problem, key, state, prev_push, prev_valid):
        jax.debug.callback(lambda: calls.append(1))
        return MODEL.expand(problem, key, state, prev_push, prev_valid)

    cfg = SearchConfig(num_iterations=12, max_depth=4, rollout="none")
    prob = make_tabular_problem(2, K, 4, p_valid=1.0)
    out = jax.jit(functools.partial(run_search, SearchModel(expand), cfg))(
        prob, jax.random.key(0), _root(), SearchHParams.vft()
    )
    jax.block_until_ready(out)
    assert len(calls) <= 1 + 12
    assert bytes_per_node(out.tree) > 0


def test_shapes_of_batched_tree():
    prob = make_tabular_problem(2, K, 4)
    out = jax.jit(functools.partial(search_batch, MODEL, CFG))(
        prob, jax.random.split(jax.random.key(0), 2), _root(0.0, 2), SearchHParams.vft()
    )
    n = CFG.num_nodes
    chex.assert_shape(out.tree.children_index, (2, n, K))
    chex.assert_shape(out.tree.top_returns, (2, n, 3))
    chex.assert_shape(out.tree.children_state.id, (2, n, K))
    chex.assert_shape(out.action.start_xy_m, (2, 2))
    _ = Expansion  # re-exported type used by models


def test_max_backup_and_config_errors():
    import pytest

    cfg = SearchConfig(num_iterations=20, max_depth=3, backup="max", rollout="none")
    prob = make_tabular_problem(6, K, 3, p_valid=1.0)
    out = _fn(cfg)(prob, jax.random.key(0), _root(), SearchHParams.vft())
    tree = out.tree
    used = np.asarray(tree.used) & (np.asarray(tree.visits) > 0)
    # "max": every recorded return at a node is at least the node's own reward
    assert np.all(np.asarray(tree.top_returns)[used][:, 0] >= np.asarray(tree.reward)[used] - 1e-6)
    with pytest.raises(ValueError, match="rollout"):
        _fn(SearchConfig(num_iterations=2, rollout="greedy"))(prob, jax.random.key(0), _root(), SearchHParams.vft())
    with pytest.raises(ValueError, match="top_weights"):
        _fn()(prob, jax.random.key(0), _root(), SearchHParams.vft(top_m=2))
