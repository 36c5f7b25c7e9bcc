"""SearchConfig(score_children="visited"): children are scored only when the search reads their
reward, and the search is the same as with "all" (every child scored at expansion)."""

from __future__ import annotations

import functools
import os

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_clutter.types import PushAction
from search.planners import PlannerHParams, make_vft_planner
from search.testing import (
    TabularState,
    cost_root,
    init_cost_params,
    make_cost_model,
    make_tabular_problem,
    stub_nets,
    tabular_model,
)
from search.tree import SearchConfig, SearchHParams, SearchModel, SearchRoot
from search.vft import run_search, search_batch

K = 3
TAB = tabular_model(K)
COST_K, COST_O = 8, 3
COST = make_cost_model(COST_K, COST_O)
COST_PARAMS = init_cost_params(jax.random.key(0), COST_O, 16, 2)
OUTPUTS = ("action", "valid", "child_index", "merged", "value", "root_visits", "root_values", "root_best")


def _cfg(score_children, iterations=30, max_depth=4):
    """score_children "all" | "visited" | "batched" (visited with SearchConfig.batch_scores)."""
    batched = score_children == "batched"
    return SearchConfig(num_iterations=iterations, max_depth=max_depth,
                        score_children="visited" if batched else score_children, batch_scores=batched)


def _row(tree, b):
    return jax.tree.map(lambda x: x[b], tree)


@functools.cache
def _cost_batch_fn(score_children):
    return jax.jit(functools.partial(search_batch, COST, _cfg(score_children)))


def _tab_root(n=None):
    root = SearchRoot.make(TabularState(jnp.int32(0)), jnp.float32(0.05))
    return root if n is None else jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), root)


def _assert_same_search(lazy, full):
    """Same outputs and same tree; children_reward of "visited" is the "all" value wherever the
    child was scored (every child that became a node at least) and 0 elsewhere."""
    for name in OUTPUTS:
        chex.assert_trees_all_equal(getattr(lazy, name), getattr(full, name))
    lt, ft = lazy.tree, full.tree
    chex.assert_trees_all_equal(lt.replace(children_reward=ft.children_reward), ft)
    lr, fr = np.asarray(lt.children_reward), np.asarray(ft.children_reward)
    assert np.all((lr == fr) | (lr == 0.0))
    became = np.asarray(ft.children_index) >= 0
    np.testing.assert_array_equal(lr[became], fr[became])
    assert np.any(became)
    return lr, fr


def _counting_tabular(log):
    """The tabular model with run-time counters in ``log``: the shape of each score call's state,
    per propose call (state id, any legal child), and the number of rewards expand computed."""

    def score(problem, state):
        jax.debug.callback(lambda s: log["score"].append(np.shape(s)), state.id)
        return TAB.score(problem, state)

    def propose(problem, key, state, prev_push, prev_valid):
        exp = TAB.propose(problem, key, state, prev_push, prev_valid)
        jax.debug.callback(lambda s, v: log["propose"].append((int(s), bool(np.any(v)))), state.id, exp.valid)
        return exp

    def expand(problem, key, state, prev_push, prev_valid):
        exp = TAB.expand(problem, key, state, prev_push, prev_valid)
        jax.debug.callback(lambda r: log.__setitem__("score_all", log["score_all"] + np.size(r)), exp.reward)
        return exp

    return SearchModel(expand=expand, propose=propose, score=score)


LOGS = {"visited": {}, "all": {}, "batched": {}}


@functools.cache
def _counting_fn(mode):
    """Unbatched search (lax.cond skips calls that are not needed) of the counting model."""
    return jax.jit(functools.partial(run_search, _counting_tabular(LOGS[mode]), _cfg(mode)))


def _run_counted(mode, prob, key):
    log = LOGS[mode]
    log.update(score=[], score_all=0, propose=[])
    out = jax.block_until_ready(_counting_fn(mode)(prob, key, _tab_root(), SearchHParams.vft()))
    jax.effects_barrier()
    return out, dict(log)


# (p_valid, p_consecutive, reward_scale) per seed; scale 1.3: some rewards reach terminal_q = 1
TAB_CASES = [(0.8, 0.4, 1.0), (1.0, 0.7, 1.3), (0.5, 0.0, 1.0), (0.9, 0.5, 1.3)]


def _tab_problem(seed):
    p_valid, p_cons, scale = TAB_CASES[seed]
    return make_tabular_problem(seed, K, 4, p_valid=p_valid, p_consecutive=p_cons, reward_scale=scale)


def test_visited_equals_all_tabular():
    unscored = 0
    terminal = 0
    for seed in range(len(TAB_CASES)):
        prob = _tab_problem(seed)
        key = jax.random.key(10 + seed)
        (lazy, _), (full, _) = (_run_counted(mode, prob, key) for mode in ("visited", "all"))
        lr, fr = _assert_same_search(lazy, full)
        unscored += int(np.sum((lr == 0.0) & (fr != 0.0)))
        terminal += int(np.sum(np.asarray(full.tree.used & (full.tree.reward >= 1.0))))
    assert unscored > 0  # "visited" really skipped some children
    assert terminal > 0  # and the terminal test on a lazily scored reward was exercised


def test_visited_scores_only_new_nodes_and_rollout_picks():
    """Unbatched: "visited" calls score once per new node and once per roll-out step that had a
    legal child, each time on one state, and never expand; "all" scores K children in each of
    the same expansions."""
    for seed in range(3):
        prob = _tab_problem(seed)
        key = jax.random.key(10 + seed)
        out, log = _run_counted("visited", prob, key)
        full_out, full_log = _run_counted("all", prob, key)
        new_nodes = int(out.tree.used.sum()) - 1
        assert new_nodes > 0
        assert log["propose"][0][0] == 0 and all(s != 0 for s, _ in log["propose"][1:])  # root first
        rollout_picks = sum(alive for _, alive in log["propose"][1:])
        assert len(log["score"]) == new_nodes + rollout_picks
        assert all(shape == () for shape in log["score"])  # one state per call, never [K]
        assert log["score_all"] == 0  # expand never ran
        assert full_log["score"] == [] and full_log["propose"] == []
        assert full_log["score_all"] == K * len(log["propose"])  # the same expansions, K scores each
        assert len(log["score"]) < full_log["score_all"]
        chex.assert_trees_all_equal(out.root_visits, full_out.root_visits)


def test_batched_scores_give_the_same_search_tabular():
    """SearchConfig(batch_scores=True): the tree of "visited" exactly (children_reward included),
    with one score call per iteration on the new node and its roll-out steps together; roll-outs
    that stop on a good reward (reward_scale 1.3) included."""
    for seed in range(len(TAB_CASES)):
        prob = _tab_problem(seed)
        key = jax.random.key(10 + seed)
        (batched, blog), (lazy, log) = (_run_counted(mode, prob, key) for mode in ("batched", "visited"))
        chex.assert_trees_all_equal(batched, lazy)
        # the callback runs once per vmapped state: each call scores max_depth of them (the node and
        # 3 roll-out steps), the unneeded ones too, and an iteration with no new node makes none
        cfg = _cfg("batched")
        assert len(blog["score"]) % cfg.max_depth == 0
        assert len(log["score"]) <= len(blog["score"]) <= cfg.num_iterations * cfg.max_depth


def test_batched_scores_under_vmap_cost_model():
    """The same under search_batch (float states and rewards), with m = 0 and with pick (m = 2)."""
    hp = SearchHParams.vft()
    keys = jax.random.split(jax.random.key(6), 4)
    for m in (0, 2):
        a, b = (jax.jit(functools.partial(search_batch, COST, SearchConfig(
            num_iterations=20, max_depth=4, score_children="visited", rollout_candidates=m, batch_scores=batched)))(
            COST_PARAMS, keys, cost_root(COST_O, 4), hp) for batched in (False, True))
        chex.assert_trees_all_equal(a, b)


def test_visited_equals_all_batched_cost_model():
    """Under vmap (the lax.conds become selects), float-valued states and rewards: the cost stub
    of the benchmarks through search_batch over B keys."""
    hp = SearchHParams.vft()
    keys = jax.random.split(jax.random.key(5), 4)
    lazy_b = _cost_batch_fn("visited")(COST_PARAMS, keys, cost_root(COST_O, 4), hp)
    full_b = _cost_batch_fn("all")(COST_PARAMS, keys, cost_root(COST_O, 4), hp)
    for b in range(4):
        _assert_same_search(_row(lazy_b, b), _row(full_b, b))


def test_config_errors():
    prob = make_tabular_problem(0, K, 3)
    hp = SearchHParams.vft()
    def run(model, cfg):  # tracing is enough: the checks run at trace time
        return jax.eval_shape(functools.partial(run_search, model, cfg), prob, jax.random.key(0), _tab_root(), hp)

    with pytest.raises(ValueError, match="rollout='random'"):
        run(TAB, SearchConfig(num_iterations=2, rollout="none", score_children="visited"))
    with pytest.raises(ValueError, match="propose and score"):
        run(SearchModel(expand=TAB.expand), SearchConfig(num_iterations=2, score_children="visited"))
    with pytest.raises(ValueError, match="propose and score"):
        run(SearchModel(expand=TAB.expand, propose=TAB.propose),
            SearchConfig(num_iterations=2, score_children="visited"))
    with pytest.raises(ValueError, match="score_children"):
        run(TAB, SearchConfig(num_iterations=2, score_children="some"))
    with pytest.raises(ValueError, match="batch_scores"):
        run(TAB, SearchConfig(num_iterations=2, batch_scores=True))
    # a model with only expand still runs with the default
    run(SearchModel(expand=TAB.expand), SearchConfig(num_iterations=2))


SLOW = pytest.mark.skipif(not os.environ.get("MJX_CLUTTER_SLOW_TESTS"),
                          reason="planner compiles (stub nets ~12 s, real nets ~50 s on 2 CPU cores); "
                                 "set MJX_CLUTTER_SLOW_TESTS=1")


def _check_vft_model_contract(nets, params, k):
    """make_vft_model's three functions, each its own program as in the search: score(child i)
    is expand's reward i bit for bit, and propose is expand with zero rewards."""
    import test_search_planners as scenes

    from mjx_clutter.push_candidates import vft_config
    from search.planners import PoseDeltaState, make_vft_model

    obs, active = scenes.CROWDED
    model = make_vft_model(nets, obs, active, 0, PlannerHParams.vft(), k, vft_config())
    args = (params, jax.random.key(1), PoseDeltaState(jnp.zeros((3, 3)), active),
            PushAction.make(jnp.zeros(2), 0.0), jnp.asarray(False))
    exp = jax.jit(model.expand)(*args)
    chex.assert_trees_all_equal(jax.jit(model.propose)(*args), exp.replace(reward=jnp.zeros(k)))
    score = jax.jit(model.score)
    scores = jnp.stack([score(params, _row(exp.states, i)) for i in range(k)])
    chex.assert_trees_all_equal(scores, exp.reward)
    assert bool(jnp.any(exp.valid)) and len(np.unique(np.asarray(exp.reward))) > 1


def test_vft_model_score_is_expand_reward_stub_nets():
    _check_vft_model_contract(stub_nets(3, num_rotations=4), None, 8)


def _planner_outputs_equal(nets, params, k, hp, keys):
    import test_search_planners as scenes

    obs, active = scenes.CROWDED
    plans = {s: jax.jit(make_vft_planner(nets, k, SearchConfig(num_iterations=5, max_depth=3, score_children=s)))
             for s in ("visited", "all")}
    for key in keys:
        lazy, full = (plans[s](params, key, obs, active, 0, hp) for s in ("visited", "all"))
        assert bool(lazy.info["searched"])
        chex.assert_trees_all_equal(lazy, full)


def test_vft_planner_visited_equals_all_stub_nets():
    """make_vft_planner (make_vft_model's propose / score) on the planner tests' stub networks:
    the same plan with "visited" and "all"."""
    _planner_outputs_equal(stub_nets(3, num_rotations=4), None, 8, PlannerHParams.vft(),
                           [jax.random.key(0), jax.random.key(1)])


@pytest.mark.slow
@SLOW
def test_vft_model_and_planner_real_tiny_nets():
    """The real nets/ (tiny random GN + small DIPN): make_vft_model's contract, and the same plan
    with "visited" and "all"."""
    nets_gn = pytest.importorskip("nets.gn")
    nets_dipn = pytest.importorskip("nets.dipn")
    from search.models import init_net_params, make_net_fns

    gn_cfg = nets_gn.GNConfig.tiny(image_size=224, padded_size=320)
    dipn_cfg = nets_dipn.DIPNConfig.small()
    nets = make_net_fns(gn_cfg, dipn_cfg)
    params = init_net_params(jax.random.key(0), gn_cfg, dipn_cfg, num_slots=3)
    _check_vft_model_contract(nets, params, 4)
    # random nets: never grasp, never stop at a terminal Q, so the search runs and expands
    hp = PlannerHParams.vft(grasp_q_threshold=1e9, search=SearchHParams.vft(terminal_q=1e9))
    _planner_outputs_equal(nets, params, 4, hp, [jax.random.key(0)])
