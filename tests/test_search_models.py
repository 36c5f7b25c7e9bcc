"""The real nets/ behind the planners' NetFns contract (tiny random networks)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_clutter.push_candidates import sample_push_candidates, vft_config
from search.planners import PlannerHParams, make_one_step_retrieval_planner

nets_gn = pytest.importorskip("nets.gn")
nets_dipn = pytest.importorskip("nets.dipn")


def test_net_fns_contract_and_one_step_planner():
    import test_search_planners as scenes

    from search.models import init_net_params, make_net_fns

    gn_cfg = nets_gn.GNConfig.tiny(image_size=224, padded_size=320)
    dipn_cfg = nets_dipn.DIPNConfig.small()
    nets = make_net_fns(gn_cfg, dipn_cfg)
    params = init_net_params(jax.random.key(0), gn_cfg, dipn_cfg, num_slots=3)
    obs, active = scenes.CROWDED
    k = 4

    def contract(params, key):
        q = nets.grasp_q_fn(params, obs)
        tq = nets.target_q_fn(q, obs, 0)
        pushes, _, _ = sample_push_candidates(key, obs, active, k, vft_config())
        d = nets.push_predict_fn(params, obs, active, pushes)
        img = nets.imagine_fn(obs, d[0], active)
        return q, tq, d, img

    q, tq, d, img = jax.eval_shape(contract, params, jax.random.key(0))  # shapes only: no compile
    assert q.shape == (16, 224, 224) and tq.shape == q.shape and d.shape == (k, 3, 3)
    assert img.seg.shape == obs.seg.shape and img.depth.dtype == jnp.float32

    plan = jax.jit(make_one_step_retrieval_planner(nets, k))
    out = plan(params, jax.random.key(0), obs, active, 0, PlannerHParams.vft(grasp_q_threshold=1e9))
    assert int(out.kind) in (0, 1) and np.isfinite(float(out.q)) and np.isfinite(float(out.info["best_q"]))


def test_finger_check_zeroes_exactly_the_blocked_grasps():
    import test_search_planners as scenes

    from search.models import init_net_params, make_net_fns

    gn_cfg = nets_gn.GNConfig.tiny(image_size=224, padded_size=320)
    dipn_cfg = nets_dipn.DIPNConfig.small()
    params = init_net_params(jax.random.key(0), gn_cfg, dipn_cfg, num_slots=3)
    obs, _ = scenes.CROWDED
    raw_fn = make_net_fns(gn_cfg, dipn_cfg).grasp_q_fn
    checked_fn = make_net_fns(gn_cfg, dipn_cfg, finger_check=nets_gn.FingerCheck()).grasp_q_fn
    raw, checked, clear = jax.jit(lambda p: (raw_fn(p, obs), checked_fn(p, obs),
                                             nets_gn.grasp_check_map(obs.depth)))(params)
    clear = np.asarray(clear)
    assert 0 < clear.mean() < 1  # a crowded scene: some grasps blocked (a finger on a neighbour, or empty jaws)
    np.testing.assert_allclose(np.asarray(checked)[clear], np.asarray(raw)[clear], rtol=1e-5, atol=1e-6)
    assert (np.asarray(checked)[~clear] == 0).all()
    # the one-object check on top: zero where the jaws sweep over two objects, as checked elsewhere
    both_fn = make_net_fns(gn_cfg, dipn_cfg, finger_check=nets_gn.FingerCheck(), one_object=True).grasp_q_fn
    both, one = jax.jit(lambda p: (both_fn(p, obs), nets_gn.one_object_map(obs.seg)))(params)
    keep = clear & np.asarray(one)
    assert (~np.asarray(one) & clear).any()  # the crowded scene has grasps across two objects
    np.testing.assert_allclose(np.asarray(both)[keep], np.asarray(raw)[keep], rtol=1e-5, atol=1e-6)
    assert (np.asarray(both)[~keep] == 0).all()
