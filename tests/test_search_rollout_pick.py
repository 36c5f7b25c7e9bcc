"""SearchConfig(rollout_candidates=m): roll-out steps after the first draw one legal child via
SearchModel.pick instead of predicting all K children."""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_clutter.types import PushAction
from search.planners import PlannerHParams, PoseDeltaState, make_vft_model
from search.testing import cost_root, init_cost_params, make_cost_model, stub_nets
from search.tree import SearchConfig, SearchHParams, SearchModel
from search.vft import run_search, search_batch

COST_K, COST_O = 8, 3
COST = make_cost_model(COST_K, COST_O)
COST_PARAMS = init_cost_params(jax.random.key(0), COST_O, 16, 2)
OUTPUTS = ("action", "valid", "child_index", "merged", "value", "root_visits", "root_values", "root_best")


@functools.cache
def _batch_fn(m):
    cfg = SearchConfig(num_iterations=20, max_depth=4, score_children="visited", rollout_candidates=m)
    return jax.jit(functools.partial(search_batch, COST, cfg))


def test_reference_pick_gives_the_same_search():
    """pick_from_propose draws as a roll-out step with m = 0 does: same trees, batched."""
    keys = jax.random.split(jax.random.key(3), 4)
    a = _batch_fn(0)(COST_PARAMS, keys, cost_root(COST_O, 4), SearchHParams.vft())
    b = _batch_fn(2)(COST_PARAMS, keys, cost_root(COST_O, 4), SearchHParams.vft())
    for name in OUTPUTS:
        chex.assert_trees_all_equal(getattr(a, name), getattr(b, name))
    chex.assert_trees_all_equal(a.tree, b.tree)


def test_config_errors():
    root = cost_root(COST_O)
    no_pick = SearchModel(expand=COST.expand, propose=COST.propose, score=COST.score)
    for model, cfg, msg in [
        (COST, SearchConfig(num_iterations=2, rollout_candidates=2), "score_children='visited'"),
        (no_pick, SearchConfig(num_iterations=2, score_children="visited", rollout_candidates=2), "with pick"),
        (COST, SearchConfig(num_iterations=2, score_children="visited", rollout_candidates=-1), ">= 0"),
    ]:
        with pytest.raises(ValueError, match=msg):
            run_search(model, cfg, COST_PARAMS, jax.random.key(0), root, SearchHParams.vft())


@functools.cache
def _vft_model_fns(m):
    import test_search_planners as scenes

    from mjx_clutter.push_candidates import vft_config

    obs, active = scenes.CROWDED
    # a wide workspace margin makes most candidates illegal after prediction (5 of 16 legal),
    # so the first chunk of m often holds none and pick runs more rounds
    hp = PlannerHParams.vft(workspace_margin_m=0.2)
    model = make_vft_model(stub_nets(3, num_rotations=4), obs, active, 0, hp, 16, vft_config())
    args = (PoseDeltaState(jnp.zeros((3, 3)), active), PushAction.make(jnp.zeros(2), 0.0), jnp.asarray(False))

    def picks(pick_keys):
        return jax.vmap(lambda kp: model.pick(None, jax.random.key(1), kp, *args, m))(pick_keys)

    propose = jax.jit(lambda: model.propose(None, jax.random.key(1), *args))
    return jax.jit(picks), propose


@pytest.mark.parametrize("m", [2])
def test_vft_model_pick_is_uniform_over_legal(m):
    """make_vft_model.pick: only legal children, each legal one about equally often, with the
    state and action propose gives that child."""
    picks, propose = _vft_model_fns(m)
    exp = propose()
    legal = np.asarray(exp.valid)
    n_legal = int(legal.sum())
    assert 2 <= n_legal <= legal.size // 2, "the scene should have several legal and illegal pushes"
    n = 300  # >= 30 per legal child: enough for the chi-square bound below
    pk = picks(jax.random.split(jax.random.key(7), n))
    assert bool(jnp.all(pk.alive))
    start = np.asarray(exp.actions.start_xy_m)
    got = np.asarray(pk.action.start_xy_m)
    ang = np.asarray(exp.actions.angle_rad)
    match = (np.abs(got[:, None] - start[None]).max(-1) < 1e-7) & (
        np.abs(np.asarray(pk.action.angle_rad)[:, None] - ang[None]) < 1e-7)
    idx = match.argmax(1)
    assert match.any(1).all()
    assert legal[idx].all(), "picked an illegal child"
    # same outcome as propose's prediction for that child
    np.testing.assert_allclose(np.asarray(pk.state.delta), np.asarray(exp.states.delta)[idx], atol=1e-6)
    counts = np.bincount(idx, minlength=legal.size)[legal]
    expected = n / n_legal
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    # chi-square with n_legal - 1 dof: mean n_legal - 1; 3x plus a margin is far in the tail
    assert chi2 < 3 * (n_legal - 1) + 15, (counts, chi2)


def test_vft_model_pick_does_not_depend_on_m():
    """m is only how many candidates a round predicts: the pick is the first legal child in the
    same random order for any m (here 1, 3 and all 16 against 2), so m is a speed setting."""
    keys = jax.random.split(jax.random.key(11), 24)
    ref = _vft_model_fns(2)[0](keys)
    for m in (1, 3, 16):
        got = _vft_model_fns(m)[0](keys)
        chex.assert_trees_all_close(got, ref, atol=1e-6)


def test_vft_planner_with_rollout_candidates_runs():
    """The VFT planner end to end with picks of 2 candidates: a searched, valid push."""
    import test_search_planners as scenes

    from search.planners import make_vft_planner

    obs, active = scenes.CROWDED
    cfg = SearchConfig(num_iterations=5, max_depth=3, score_children="visited", rollout_candidates=2)
    plan = jax.jit(make_vft_planner(stub_nets(3, num_rotations=4), 8, cfg))
    hp = PlannerHParams.vft(grasp_q_threshold=1e9)
    out = plan(None, jax.random.key(0), obs, active, 0, hp)
    assert bool(out.info["searched"])
    assert bool(jnp.isfinite(out.info["value"]))


def test_vft_model_pick_that_is_not_live_ends_after_one_round():
    """pick(live=False) (a stopped roll-out that a vmapped lax.cond still runs) predicts one
    chunk and stops, where a live pick with no legal child tries all K / m chunks; live rows of
    a mixed batch get the same picks as in an all-live batch."""
    import test_search_planners as scenes

    from mjx_clutter.push_candidates import vft_config
    from search.planners import dipn_transition

    obs, active = scenes.CROWDED
    nets = stub_nets(3, num_rotations=4)
    calls = []

    def counted(params, key, state, obs, pushes):
        jax.debug.callback(lambda x: calls.append(1), pushes.angle_rad[0])
        return dipn_transition(nets)(params, key, state, obs, pushes)

    args = (PoseDeltaState(jnp.zeros((3, 3)), active), PushAction.make(jnp.zeros(2), 0.0), jnp.asarray(False))
    keys = jax.random.split(jax.random.key(7), 8)

    def run(min_target_px, live):
        hp = PlannerHParams.vft(workspace_margin_m=0.2, min_target_px=min_target_px)
        model = make_vft_model(nets, obs, active, 0, hp, 16, vft_config(), transition=counted)
        calls.clear()
        pk = jax.jit(jax.vmap(lambda kp, lv: model.pick(None, jax.random.key(1), kp, *args, 2, live=lv)))(keys, live)
        jax.block_until_ready(pk)
        return pk, len(calls)

    # no child is legal where the target must keep more pixels than the image has: nothing is alive
    dead_live, n_live = run(1e9, jnp.ones(8, bool))
    dead_stopped, n_stopped = run(1e9, jnp.zeros(8, bool))
    assert not bool(jnp.any(dead_live.alive)) and not bool(jnp.any(dead_stopped.alive))
    assert n_live == 8 * n_stopped, (n_live, n_stopped)  # 16 candidates, 2 a round: 8 rounds against 1
    mixed = jnp.arange(8) % 2 == 0
    all_live, _ = run(50.0, jnp.ones(8, bool))
    some_live, _ = run(50.0, mixed)
    chex.assert_trees_all_equal(jax.tree.map(lambda x: x[mixed], all_live), jax.tree.map(lambda x: x[mixed], some_live))
