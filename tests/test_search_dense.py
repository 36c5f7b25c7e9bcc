"""SearchConfig.dense_parts / search.guard.when(parts=): under vmap the guarded work runs only for
the episodes that need it, packed into chunks, with the results of computing every episode."""

from __future__ import annotations

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from search.guard import when, when_each
from search.testing import cost_root, init_cost_params, make_cost_model
from search.tree import SearchConfig, SearchHParams
from search.vft import run_search, search_batch

W = jax.random.normal(jax.random.key(0), (4, 3))


def _counted(log):
    """x [4] -> W^T x + c [3]; logs one entry per lane it is computed for."""
    def fn(x, c):
        jax.debug.callback(lambda v: log.append(float(v)), x[0])
        return jnp.tanh(W.T @ x) + c
    return fn


@pytest.mark.parametrize("parts", [1, 3, 4, 8])
def test_when_parts_computes_only_the_needed_episodes(parts):
    x = jax.random.normal(jax.random.key(1), (8, 4))
    c = jnp.float32(0.5)  # unbatched operand
    for p in ([1, 0, 0, 1, 0, 0, 1, 0], [0] * 8, [1] * 8):
        p = jnp.asarray(p, bool)
        ref_log, log = [], []
        ref = jax.vmap(lambda xi, pi: when(pi, _counted(ref_log), xi, c))(x, p)
        got = jax.vmap(lambda xi, pi: when(pi, _counted(log), xi, c, parts=parts))(x, p)
        np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-6, atol=1e-6)
        assert np.all(np.asarray(got)[~np.asarray(p)] == 0)
        chunk = -(-8 // parts)
        assert len(ref_log) == 8  # the select computes every episode
        assert len(log) == -(-int(p.sum()) // chunk) * chunk  # whole chunks of the needed ones only
        # only needed episodes were computed (a last chunk's spare places repeat one of them)
        assert set(log) == {float(v) for v in np.asarray(x)[np.asarray(p), 0]}


def test_when_parts_unbatched_and_with_unbatched_predicate():
    x = jax.random.normal(jax.random.key(2), (5, 4))
    log = []
    got = jax.vmap(lambda xi: when(jnp.asarray(True), _counted(log), xi, 0.0, parts=2))(x)
    np.testing.assert_allclose(np.asarray(got), np.asarray(jnp.tanh(x @ W)), rtol=1e-6, atol=1e-6)
    assert float(jnp.abs(when(jnp.asarray(False), _counted([]), x[0], 0.0, parts=2)).sum()) == 0
    with pytest.raises(ValueError, match=">= 0"):
        when(jnp.asarray(True), _counted([]), x[0], 0.0, parts=-1)


@pytest.mark.parametrize("parts", [0, 1, 5])
def test_when_each_packs_episode_item_lanes(parts):
    """[B, n] lanes: the needed ones computed (whole chunks of ceil(B n / parts)), zeros elsewhere,
    per-episode shared operands read by every item of their episode."""
    b, n = 6, 3
    xs = jax.random.normal(jax.random.key(3), (b, n, 4))
    shift = jnp.arange(b, dtype=jnp.float32)  # batched shared operand
    p = jax.random.bernoulli(jax.random.key(4), 0.4, (b, n))
    log = []
    fn = lambda s, x: _counted(log)(x, s)
    got = jax.vmap(lambda pi, si, xi: when_each(pi, fn, si, xi, parts))(p, shift, xs)
    want = jnp.where(p[..., None], jnp.tanh(xs @ W) + shift[:, None, None], 0.0)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=1e-6)
    if parts:
        chunk = -(-b * n // parts)
        assert len(log) == -(-int(p.sum()) // chunk) * chunk
    else:
        assert len(log) == b * n
    # one episode, no vmap: lax.cond on any(pred), then the select
    one = when_each(p[0], fn, shift[0], xs[0], parts)
    np.testing.assert_allclose(np.asarray(one), np.asarray(want[0]), rtol=1e-6, atol=1e-6)


COST_K, COST_O = 8, 3
COST = make_cost_model(COST_K, COST_O)
COST_PARAMS = init_cost_params(jax.random.key(0), COST_O, 16, 2)


@functools.cache
def _cost_fn(m, batched, parts):
    cfg = SearchConfig(num_iterations=24, max_depth=4, score_children="visited", rollout_candidates=m,
                       batch_scores=batched, dense_parts=parts)
    return jax.jit(functools.partial(search_batch, COST, cfg))


@pytest.mark.parametrize("m,batched", [(0, False), (2, True)])
def test_dense_search_is_the_same_search(m, batched):
    """The cost stub under search_batch, with a terminal threshold that some states reach (so the
    episodes need different work each iteration): the same trees with dense_parts 3 as with 0."""
    keys = jax.random.split(jax.random.key(7), 6)
    ref0 = _cost_fn(m, batched, 0)(COST_PARAMS, keys, cost_root(COST_O, 6), SearchHParams.vft())
    rewards = np.asarray(ref0.tree.reward)[np.asarray(ref0.tree.used)]
    hp = SearchHParams.vft(terminal_q=float(np.quantile(rewards, 0.7)))
    ref = _cost_fn(m, batched, 0)(COST_PARAMS, keys, cost_root(COST_O, 6), hp)
    got = _cost_fn(m, batched, 3)(COST_PARAMS, keys, cost_root(COST_O, 6), hp)
    assert np.asarray(ref.tree.terminal).any(), "the threshold should end some nodes"
    chex.assert_trees_all_close(got, ref, rtol=1e-5, atol=1e-6)


def test_dense_parts_config_error():
    root = cost_root(COST_O)
    cfg = SearchConfig(num_iterations=2, score_children="visited", dense_parts=-1)
    with pytest.raises(ValueError, match="dense_parts"):
        run_search(COST, cfg, COST_PARAMS, jax.random.key(0), root, SearchHParams.vft())


def test_dense_vft_planner_is_the_same_plan():
    """The VFT planner on stub nets, 4 episodes vmapped on two scenes with a grasp threshold
    between their root Qs (one scene grasps at once, the other searches), VFT's terminal rule
    on: the same plans with dense parts as without."""
    import test_search_planners as scenes

    from search.planners import PlannerHParams, make_vft_planner
    from search.testing import stub_nets

    (crowded, active), (alone, _) = scenes.CROWDED, scenes.ALONE
    base = SearchConfig(num_iterations=8, max_depth=3, score_children="visited", rollout_candidates=2,
                        batch_scores=True)
    keys = jax.random.split(jax.random.key(5), 4)
    obs = jax.tree.map(lambda a, b: jnp.stack([a, b, a, b]), crowded, alone)
    q = scenes._target_q(crowded), scenes._target_q(alone)
    assert q[0] != q[1]
    hp = PlannerHParams.vft(grasp_q_threshold=float(np.mean(q)))
    outs = []
    for parts in (0, 2):
        plan = make_vft_planner(stub_nets(3, num_rotations=4), 8, dataclasses.replace(base, dense_parts=parts))
        outs.append(jax.jit(jax.vmap(plan, in_axes=(None, 0, 0, None, None, None)))(None, keys, obs, active, 0, hp))
    searched = np.asarray(outs[0].info["searched"])
    assert searched.any() and not searched.all()
    chex.assert_trees_all_close(outs[1].push, outs[0].push, atol=1e-6)
    chex.assert_trees_all_close(outs[1].kind, outs[0].kind)
    chex.assert_trees_all_close(outs[1].info, outs[0].info, rtol=1e-5, atol=1e-6)
