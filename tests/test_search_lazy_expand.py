"""SearchConfig(lazy_expand=True): a node's K children are proposed when the selection first
reaches it, not when it is created; a new node's roll-out starts with a pick. With the reference
pick (pick_from_propose) it is the same search; the leaves never selected again are never proposed."""

from __future__ import annotations

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from search.planners import PlannerHParams, PoseDeltaState, make_vft_model
from search.testing import cost_root, init_cost_params, make_cost_model, stub_nets
from search.tree import SearchConfig, SearchHParams, SearchRoot, pick_from_propose
from search.vft import run_search, search_batch

COST_K, COST_O = 8, 3
COST = make_cost_model(COST_K, COST_O)
COST_PARAMS = init_cost_params(jax.random.key(0), COST_O, 16, 2)
OUTPUTS = ("action", "valid", "child_index", "merged", "value", "root_visits", "root_values", "root_best")
# what the selection, the roll-outs and the backups made; children_* of never-proposed nodes and the
# eager search's cached roll-out rewards of non-node children are the only tree fields that differ
NODE_FIELDS = ("state", "parent", "action_index", "depth", "reward", "discount", "in_push", "in_push_valid",
               "visits", "top_returns", "terminal", "used", "children_index")


@functools.cache
def _fn(lazy, batched, parts):
    cfg = SearchConfig(num_iterations=24, max_depth=4, score_children="visited", rollout_candidates=2,
                       batch_scores=batched, dense_parts=parts, lazy_expand=lazy)
    return jax.jit(functools.partial(search_batch, COST, cfg))


def _same_nodes(got, ref):
    for name in OUTPUTS:
        chex.assert_trees_all_equal(getattr(got, name), getattr(ref, name))
    for name in NODE_FIELDS:
        chex.assert_trees_all_equal(getattr(got.tree, name), getattr(ref.tree, name))


@pytest.mark.parametrize("batched,parts", [(False, 0), (True, 3)])
def test_lazy_expand_is_the_same_search_with_the_reference_pick(batched, parts):
    """The cost stub (its pick is pick_from_propose), 6 episodes, a terminal threshold some states
    reach: the same nodes, visits, returns and actions; fewer nodes proposed; the proposed ones
    hold the children an eager expansion gave them."""
    keys = jax.random.split(jax.random.key(7), 6)
    eager0 = _fn(False, batched, 0)(COST_PARAMS, keys, cost_root(COST_O, 6), SearchHParams.vft())
    rewards = np.asarray(eager0.tree.reward)[np.asarray(eager0.tree.used)]
    hp = SearchHParams.vft(terminal_q=float(np.quantile(rewards, 0.7)))
    eager = _fn(False, batched, 0)(COST_PARAMS, keys, cost_root(COST_O, 6), hp)
    lazy = _fn(True, batched, parts)(COST_PARAMS, keys, cost_root(COST_O, 6), hp)
    assert np.asarray(eager.tree.terminal).any(), "the threshold should end some nodes"
    _same_nodes(lazy, eager)
    proposed, proposed_eager = np.asarray(lazy.tree.expanded), np.asarray(eager.tree.expanded)
    assert proposed.sum() < proposed_eager.sum(), "some leaves should never be proposed"
    assert not (proposed & ~proposed_eager).any()
    for name in ("children_action", "children_state", "children_valid", "children_terminal"):
        for a, b in zip(jax.tree.leaves(getattr(lazy.tree, name)), jax.tree.leaves(getattr(eager.tree, name))):
            np.testing.assert_array_equal(np.asarray(a)[proposed], np.asarray(b)[proposed])


def test_lazy_expand_one_episode_and_config_errors():
    """run_search on one episode (lax.cond, no vmap) gives batch row 0's search; m = 0 is refused."""
    keys = jax.random.split(jax.random.key(7), 2)
    ref = _fn(False, True, 0)(COST_PARAMS, keys, cost_root(COST_O, 2), SearchHParams.vft())
    cfg = SearchConfig(num_iterations=24, max_depth=4, score_children="visited", rollout_candidates=2,
                       batch_scores=True, lazy_expand=True)
    one = jax.jit(functools.partial(run_search, COST, cfg))(
        COST_PARAMS, keys[0], cost_root(COST_O), SearchHParams.vft())
    _same_nodes(one, jax.tree.map(lambda x: x[0], ref))
    for bad in (dataclasses.replace(cfg, rollout_candidates=0), dataclasses.replace(cfg, max_depth=1)):
        with pytest.raises(ValueError, match="lazy_expand"):
            run_search(COST, bad, COST_PARAMS, keys[0], cost_root(COST_O), SearchHParams.vft())


def test_lazy_expand_vft_model_on_stub_nets():
    """make_vft_model (stub nets): with pick_from_propose in place of its own pick, the lazy search
    is the eager one; with its own pick it searches as many iterations and proposes fewer nodes."""
    import test_search_planners as scenes

    from mjx_clutter.push_candidates import vft_config

    obs, active = scenes.CROWDED
    model = make_vft_model(stub_nets(3, num_rotations=4), obs, active, 0, PlannerHParams.vft(), 8, vft_config())
    exact = dataclasses.replace(model, pick=pick_from_propose(model.propose))
    root = SearchRoot.make(PoseDeltaState(jnp.zeros((3, 3)), active), 0.1)
    base = SearchConfig(num_iterations=10, max_depth=3, score_children="visited", rollout_candidates=2,
                        batch_scores=True)
    hp = SearchHParams.vft(terminal_q=1e9)

    def run(m, lazy):
        return jax.jit(functools.partial(run_search, m, dataclasses.replace(base, lazy_expand=lazy)))(
            None, jax.random.key(4), root, hp)

    eager, lazy = run(exact, False), run(exact, True)
    for name in OUTPUTS:
        chex.assert_trees_all_close(getattr(lazy, name), getattr(eager, name), atol=1e-6)
    own = run(model, True)
    assert int(own.root_visits.sum()) == int(eager.root_visits.sum()) == base.num_iterations
    assert int(np.asarray(own.tree.expanded).sum()) < int(np.asarray(eager.tree.expanded).sum())
    assert bool(own.valid)
