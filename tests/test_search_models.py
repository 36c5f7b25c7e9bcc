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


def test_gn_window_of_the_whole_frame_plans_as_the_whole_frame():
    """make_net_fns(gn_window_px=padded_size): the children's square is the whole frame, so the
    one-step planner scores every child as without the window (inside the 64 px target window):
    the same plan. The head has no GroupNorm here: with one, the children are normalised with
    their root's statistics (focus_ref_fn), which is the approximation itself."""
    import test_search_planners as scenes

    from search.models import init_net_params, make_net_fns

    gn_cfg = nets_gn.GNConfig.tiny(image_size=224, padded_size=320, head_norm="none")
    dipn_cfg = nets_dipn.DIPNConfig.small()
    params = init_net_params(jax.random.key(0), gn_cfg, dipn_cfg, num_slots=3)
    obs, active = scenes.CROWDED
    hp = PlannerHParams.vft(grasp_q_threshold=1e9)
    outs = []
    for window in (None, 320):
        nets = make_net_fns(gn_cfg, dipn_cfg, gn_window_px=window)
        assert (nets.focused_q_fn is None) == (window is None)
        plan = jax.jit(make_one_step_retrieval_planner(nets, 4))
        outs.append(plan(params, jax.random.key(0), obs, active, 0, hp))
    np.testing.assert_allclose(float(outs[1].info["best_q"]), float(outs[0].info["best_q"]), rtol=1e-5, atol=1e-6)
    assert int(outs[1].kind) == int(outs[0].kind)
    np.testing.assert_allclose(np.asarray(outs[1].push.start_xy_m), np.asarray(outs[0].push.start_xy_m))
    with pytest.raises(ValueError, match="net_px"):
        make_net_fns(gn_cfg, dipn_cfg, gn_window_px=100)


def test_vft_planner_with_a_gn_window_traces_with_the_roots_statistics():
    """The VFT planner with gn_window_px and a GroupNorm head: the root's statistics reach every
    score (lazy scores, roll-out picks, batched scores) and the plan has the usual shapes."""
    import test_search_planners as scenes

    from search.models import init_net_params, make_net_fns
    from search.planners import make_vft_planner
    from search.tree import SearchConfig

    gn_cfg = nets_gn.GNConfig.tiny(image_size=224, padded_size=320)
    dipn_cfg = nets_dipn.DIPNConfig.small()
    params = init_net_params(jax.random.key(0), gn_cfg, dipn_cfg, num_slots=3)
    obs, active = scenes.CROWDED
    cfg = SearchConfig(num_iterations=2, max_depth=3, score_children="visited", rollout_candidates=2, batch_scores=True)
    for stats in ("frame", "cells"):
        plan = make_vft_planner(make_net_fns(gn_cfg, dipn_cfg, gn_window_px=128, gn_window_stats=stats), 4, cfg)
        out = jax.eval_shape(plan, params, jax.random.key(0), obs, active, 0,
                             PlannerHParams.vft(grasp_q_threshold=1e9))
        assert out.kind.shape == () and out.push.start_xy_m.shape == (2,)
    with pytest.raises(ValueError, match="gn_window_stats"):
        make_net_fns(gn_cfg, dipn_cfg, gn_window_px=128, gn_window_stats="own")


def test_focused_window_fn_gives_the_whole_maps_max_and_sum():
    """focused_window_fn (the window's maps alone) against focused_q_fn (pasted into the image):
    the same max and sum, with the finger and one-object checks and the grasp memory on, for a
    target inside the image and one whose window leaves it."""
    import test_search_planners as scenes

    from search.grasp_memory import MemoryParams, with_grasp_memory
    from search.models import init_net_params, make_net_fns

    gn_cfg = nets_gn.GNConfig.tiny(image_size=224, padded_size=320)
    dipn_cfg = nets_dipn.DIPNConfig.small()
    params = init_net_params(jax.random.key(3), gn_cfg, dipn_cfg, num_slots=3)
    edge, _ = scenes._scene([(0, 0, 18, 200, 224, 0.04), (1, 18, 40, 190, 224, 0.05)])
    nets = make_net_fns(gn_cfg, dipn_cfg, gn_window_px=128, finger_check=nets_gn.FingerCheck(), one_object=True)
    memory = with_grasp_memory(nets)
    avoid = jax.random.bernoulli(jax.random.key(4), 0.3, (16, 224, 224))
    mp = MemoryParams(inner=params, avoid=avoid, q_cap=jnp.float32(0.45))
    def both(fns):
        return jax.jit(lambda p, o, r: (fns.focused_q_fn(p, o, 0, r), fns.focused_window_fn(p, o, 0, r)))

    cases = ((both(nets), params), (both(memory), mp))
    focus_ref = jax.jit(nets.focus_ref_fn)
    for obs in (scenes.CROWDED[0], edge):
        ref = focus_ref(params, obs)
        for fn, p in cases:
            full, (win, origin) = fn(p, obs, ref)
            full, win = np.asarray(full), np.asarray(win)
            assert win.shape == (16, 64, 64)
            assert full.max() > 0
            np.testing.assert_allclose(max(win.max(), 0.0), full.max(), rtol=1e-6)
            np.testing.assert_allclose(win.sum(), full.sum(), rtol=1e-5)
            # the window is the whole map's square at origin (0 past the image's edge)
            r0, c0 = (int(v) for v in np.asarray(origin))
            pad = np.pad(full, ((0, 0), (64, 64), (64, 64)))
            np.testing.assert_allclose(win, pad[:, r0 + 64:r0 + 128, c0 + 64:c0 + 128], rtol=1e-6, atol=1e-7)
    assert int(np.asarray(origin)[0]) < 0  # the edge scene's window leaves the image
