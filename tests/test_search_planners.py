"""Planners on hand-drawn scenes with stub networks (search.testing)."""

from __future__ import annotations

import dataclasses
import functools
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_clutter import geometry
from mjx_clutter.types import Obs, PushAction
from search.planners import (
    GRASP,
    PUSH,
    PlannerHParams,
    PoseDeltaState,
    grasp_from_q_map,
    make_dipn_planner,
    make_grasp_only_planner,
    make_one_step_retrieval_planner,
    make_random_push_planner,
    make_vft_planner,
)
from search.testing import stub_nets
from search.tree import SearchConfig

H = geometry.IMAGE_SIZE
O = 3
K = 16
NETS = stub_nets(O, num_rotations=4)  # 4 grasp angles keep the CPU tests fast
SEARCH = SearchConfig(num_iterations=6, max_depth=3)


def _scene(boxes, active=(True, True, False)):
    seg = np.zeros((H, H), np.int32)
    depth = np.zeros((H, H), np.float32)
    colour = np.zeros((H, H, 3), np.uint8)
    for slot, r0, r1, c0, c1, z in boxes:
        seg[r0:r1, c0:c1] = slot + 1
        depth[r0:r1, c0:c1] = z
        colour[r0:r1, c0:c1] = geometry.TABLEAU10[slot]
    return Obs(colour=jnp.asarray(colour), depth=jnp.asarray(depth), seg=jnp.asarray(seg)), jnp.asarray(active)


TARGET = (0, 100, 125, 100, 125, 0.05)
CROWDED = _scene([TARGET, (1, 100, 125, 125, 150, 0.05)])
ALONE = _scene([TARGET, (1, 30, 55, 170, 195, 0.05)])


def _target_q(obs, target=0):
    q = NETS.target_q_fn(NETS.grasp_q_fn(None, obs), obs, target)
    return float(q.max())


def _after(obs, active, push: PushAction):
    pushes = jax.tree.map(lambda x: x[None], push)
    d = NETS.push_predict_fn(None, obs, active, pushes)[0]
    return NETS.imagine_fn(obs, d, active)


@functools.cache
def _planner(name):
    if name == "vft":
        plan = make_vft_planner(NETS, K, SEARCH)
    elif name == "dipn":
        plan = make_dipn_planner(NETS, K)
    elif name == "one_step":
        plan = make_one_step_retrieval_planner(NETS, K, quantise_push_angle=False)
    elif name == "one_step_turned":
        plan = make_one_step_retrieval_planner(NETS, K, quantise_push_angle=True)
    elif name == "grasp_only":
        plan = make_grasp_only_planner(NETS)
    elif name == "random":
        plan = make_random_push_planner(NETS, K)
    else:
        raise KeyError(name)
    return jax.jit(plan)


def test_grasp_from_q_map_conventions():
    q = jnp.zeros((16, H, H)).at[5, 40, 60].set(0.9)
    depth = jnp.zeros((H, H)).at[40, 60].set(0.03)
    g, qv = grasp_from_q_map(q, depth)
    np.testing.assert_allclose(np.asarray(g.xy_m), np.asarray(geometry.pixel_to_world(jnp.array([40, 60]))))
    np.testing.assert_allclose(float(g.angle_rad), 5 * math.pi / 8, rtol=1e-6)
    np.testing.assert_allclose(float(g.z_m), 0.005)  # max(0.03 - 0.04, 0.005)
    assert float(qv) == np.float32(0.9)


def test_vft_grasps_an_isolated_target():
    obs, active = ALONE
    out = _planner("vft")(None, jax.random.key(0), obs, active, 0, PlannerHParams.vft())
    assert int(out.kind) == GRASP and not bool(out.info["searched"])
    rc = np.asarray(geometry.world_to_pixel(out.grasp.xy_m))
    assert 100 <= rc[0] < 125 and 100 <= rc[1] < 125
    np.testing.assert_allclose(float(out.grasp.z_m), 0.01, atol=1e-6)


def test_vft_pushes_a_crowded_target_free():
    obs, active = CROWDED
    q0 = _target_q(obs)
    assert q0 < 0.8
    out = _planner("vft")(None, jax.random.key(0), obs, active, 0, PlannerHParams.vft())
    assert int(out.kind) == PUSH and bool(out.info["searched"])
    assert float(out.info["value"]) > q0
    assert _target_q(_after(obs, active, out.push)) > q0
    fs = jax.tree.map(np.asarray, out.info["foresight"])  # the root's best children, best first
    assert fs["valid"].all() and fs["child"].shape == (3,) and len(set(fs["child"])) == 3
    assert (np.diff(fs["value"]) <= 0).all() and fs["value"][0] == float(out.info["value"])
    assert (fs["visits"] > 0).all() and fs["delta"].shape == (3, active.shape[0], 3)
    if not bool(out.info["merged"]):
        np.testing.assert_allclose(fs["push_start_m"][0], np.asarray(out.push.start_xy_m), atol=1e-6)
    assert np.abs(fs["delta"][0]).max() > 0  # the best child moves something
    alone = _planner("vft")(None, jax.random.key(0), *ALONE, 0, PlannerHParams.vft())
    assert not np.asarray(alone.info["foresight"]["valid"]).any()  # grasped without a search


@pytest.mark.parametrize("score_children, m", [("visited", 2), ("all", 0)])  # propose and pick; expand
def test_vft_target_pixels_without_images_make_the_same_search(score_children, m):
    """NetFns.target_pixels_fn (the real imagination's windowed count) in place of counting the
    target on every imagined child: the same legality, so the same search, bit for bit."""
    from nets.imagine import imagine, target_pixels

    full = dataclasses.replace(NETS, imagine_fn=lambda o, d, a: imagine(o, o.seg, d, a))
    windowed = dataclasses.replace(full, target_pixels_fn=lambda o, d, a, t: target_pixels(o, o.seg, d, a, t, 64))
    obs, active = _scene([(0, 100, 125, 100, 125, 0.03), (1, 100, 125, 125, 150, 0.05)])  # pushed over the target
    cfg = dataclasses.replace(SEARCH, score_children=score_children, rollout_candidates=m)
    hp = PlannerHParams.vft(grasp_q_threshold=1e9, min_target_px=400.0)  # some children fall under it
    outs = [jax.jit(make_vft_planner(n, K, cfg))(None, jax.random.key(1), obs, active, 0, hp) for n in (full, windowed)]
    chex.assert_trees_all_equal(outs[0], outs[1])
    assert int(outs[0].kind) == PUSH and bool(outs[0].info["searched"])
    if score_children == "all":
        return
    loose = jax.jit(make_vft_planner(windowed, K, cfg))(None, jax.random.key(1), obs, active, 0,
                                                        hp.replace(min_target_px=0.0))
    differs = [not np.array_equal(np.asarray(a), np.asarray(b))
               for a, b in zip(jax.tree.leaves(loose), jax.tree.leaves(outs[1]))]
    assert any(differs)  # the count decides legality in this scene


@pytest.mark.parametrize("score_children", ["all", "visited"])
def test_vft_children_in_chunks_make_the_same_search(score_children):
    """candidate_batch changes only how many children are predicted at once, not the search."""
    obs, active = CROWDED
    cfg = dataclasses.replace(SEARCH, score_children=score_children)
    outs = [jax.jit(make_vft_planner(NETS, K, cfg, candidate_batch=b))(
        None, jax.random.key(0), obs, active, 0, PlannerHParams.vft()) for b in (None, 5)]
    for a, b in zip(jax.tree.leaves(outs[0]), jax.tree.leaves(outs[1])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    assert int(outs[1].kind) == PUSH
    with pytest.raises(ValueError, match="candidate_batch"):
        make_vft_planner(NETS, K, cfg, candidate_batch=0)(None, jax.random.key(0), obs, active, 0,
                                                           PlannerHParams.vft())


def test_vft_physics_oracle_hook():
    """A plugged simulator transition is what the search uses: one that throws every object off
    the table makes every push illegal, so the planner falls back to grasping."""
    calls = []

    def sim_transition(params, key, state: PoseDeltaState, actions: PushAction) -> PoseDeltaState:
        calls.append(1)  # trace-time
        k = actions.angle_rad.shape[0]
        delta = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0]), (k,) + state.delta.shape)
        return PoseDeltaState(delta, jnp.broadcast_to(state.active, (k,) + state.active.shape))

    plan = jax.jit(make_vft_planner(NETS, K, SEARCH, sim_transition=sim_transition))
    obs, active = CROWDED
    out = plan(None, jax.random.key(0), obs, active, 0, PlannerHParams.vft())
    assert calls and int(out.kind) == GRASP and bool(out.info["searched"])


def test_dipn_planner():
    obs, active = CROWDED
    hp = PlannerHParams.dipn()
    out = _planner("dipn")(None, jax.random.key(0), obs, active, -1, hp)
    assert int(out.kind) == PUSH
    assert float(out.info["best_max"]) > float(out.q)
    fs = jax.tree.map(np.asarray, out.info["foresight"])  # the best pushes by Q sum, best first
    assert fs["valid"][0] and (fs["visits"] == -1).all() and fs["delta"].shape == (3, active.shape[0], 3)
    np.testing.assert_allclose(fs["push_start_m"][0], np.asarray(out.push.start_xy_m), atol=1e-6)
    assert fs["value"][0] == float(out.info["best_max"])
    # thresholds are traced: a low grasp threshold makes it grasp, without recompiling
    out2 = _planner("dipn")(None, jax.random.key(0), obs, active, -1, PlannerHParams.dipn(grasp_q_threshold=0.1))
    assert int(out2.kind) == GRASP
    # a single visible object: always grasp
    one, act1 = _scene([TARGET], (True, False, False))
    assert int(_planner("dipn")(None, jax.random.key(0), one, act1, -1, hp).kind) == GRASP


def test_one_step_retrieval_planner():
    obs, active = CROWDED
    out = _planner("one_step")(None, jax.random.key(0), obs, active, 0, PlannerHParams.vft())
    assert int(out.kind) == PUSH and bool(out.info["improved"])
    assert _target_q(_after(obs, active, out.push)) > float(out.q)
    fs = jax.tree.map(np.asarray, out.info["foresight"])
    assert fs["valid"][0] and fs["value"][0] == float(out.info["best_q"]) \
        and (np.diff(fs["value"][fs["valid"]]) <= 0).all()
    alone, act = ALONE
    assert int(_planner("one_step")(None, jax.random.key(0), alone, act, 0, PlannerHParams.vft()).kind) == GRASP


def test_one_step_imagines_the_push_it_executes():
    # the executed push is turned to one of 16 directions; its imagined Q is that of the turned push
    obs, active = CROWDED
    out = _planner("one_step_turned")(None, jax.random.key(0), obs, active, 0, PlannerHParams.vft())
    assert int(out.kind) == PUSH
    turns = float(out.push.angle_rad) / (math.pi / 8)
    assert abs(turns - round(turns)) < 1e-5
    np.testing.assert_allclose(float(out.info["imagined_q"]), _target_q(_after(obs, active, out.push)), rtol=1e-5)
    fs = jax.tree.map(np.asarray, out.info["foresight"])
    angles = np.arctan2(*(fs["push_end_m"] - fs["push_start_m"])[fs["valid"]].T[::-1]) / (math.pi / 8)
    np.testing.assert_allclose(angles, np.round(angles), atol=1e-4)


def test_grasp_only_and_random_push_planners():
    obs, active = CROWDED
    hp = PlannerHParams.vft()
    g = _planner("grasp_only")(None, jax.random.key(0), obs, active, 0, hp)
    assert int(g.kind) == GRASP
    rc = np.asarray(geometry.world_to_pixel(g.grasp.xy_m))
    assert int(obs.seg[int(round(rc[0])), int(round(rc[1]))]) == 1  # on the target
    r = _planner("random")(None, jax.random.key(0), obs, active, 0, hp)
    assert int(r.kind) == PUSH
    r2 = jax.jit(make_random_push_planner(NETS, K))(None, jax.random.key(0), obs, active, 0, hp, r.push, True)
    assert int(r2.kind) == GRASP


def test_planners_vmap_over_episodes_without_retrace():
    def plan(params, key, obs, active, target, hp):
        return make_one_step_retrieval_planner(NETS, K)(params, key, obs, active, target, hp)

    fn = jax.jit(jax.vmap(chex.assert_max_traces(plan, n=1), in_axes=(None, 0, 0, 0, 0, None)))
    (o1, a1), (o2, a2) = CROWDED, ALONE
    obs = jax.tree.map(lambda x, y: jnp.stack([x, y]), o1, o2)
    act = jnp.stack([a1, a2])
    keys = jax.random.split(jax.random.key(0), 2)
    out = fn(None, keys, obs, act, jnp.array([0, 0]), PlannerHParams.vft())
    out = fn(None, keys, obs, act, jnp.array([0, 1]), PlannerHParams.vft(grasp_q_threshold=0.5))
    assert out.kind.shape == (2,)
    chex.clear_trace_counter()


@pytest.mark.parametrize("plan_batch", [0, 1, 2])
def test_episode_mapping_with_a_params_prefix(plan_batch):
    # the physics oracle's params are a prefix spec: shared nets, per-episode roots; a sweep's
    # grid points are more episodes, each with its own hyperparameter
    from search.episode_runner import over_episodes

    def plan(params, x, scale):
        return {"y": scale * (params["nets"]["w"] @ x) + params["root"].sum()}

    b = 6  # 2 grid points x 3 episodes, grid-major
    rng = np.random.default_rng(0)
    w = jnp.asarray(rng.normal(size=(2, 4)), jnp.float32)
    root = jnp.asarray(rng.normal(size=(b, 5)), jnp.float32)
    x = jnp.asarray(rng.normal(size=(b, 4)), jnp.float32)
    scale = jnp.repeat(jnp.array([1.0, -2.0]), 3)
    acting = jnp.ones((b,), bool)
    axes = ({"nets": None, "root": 0}, 0, 0)
    f = jax.jit(over_episodes(plan, axes, plan_batch))
    got = np.asarray(f({"nets": {"w": w}, "root": root}, x, scale, acting)["y"])
    want = (np.asarray(scale)[:, None] * np.einsum("ij,ej->ei", np.asarray(w), np.asarray(x))
            + np.asarray(root).sum(-1)[:, None])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_on_episode_ticks_once_per_running_episode():
    """The CPU path's progress callback fires once per running episode, from the compiled call."""
    from search.episode_runner import over_episodes

    ticks = []

    def plan(w, x):
        return {"y": w @ x}

    w = jnp.ones((2, 4), jnp.float32)
    x = jnp.arange(12, dtype=jnp.float32).reshape(3, 4)
    acting = jnp.array([True, False, True])
    axes = (None, 0)
    f = jax.jit(over_episodes(plan, axes, 1, lambda: ticks.append(1)))
    out = jax.block_until_ready(f.lower(w, x, acting).compile()(w, x, acting))
    assert len(ticks) == 2
    np.testing.assert_allclose(np.asarray(out["y"])[[0, 2]], np.asarray(x)[[0, 2]] @ np.asarray(w).T)
    assert not np.asarray(out["y"])[1].any()  # the finished episode was skipped


def test_chunked_episodes_run_running_ones_first_and_skip_idle_chunks():
    """plan_batch k > 1: the running episodes' decisions are their own, whatever their place; a
    chunk of finished episodes is not planned (zeros), so a step with few left costs few chunks."""
    from search.episode_runner import over_episodes

    calls = []

    def plan(w, x):
        jax.debug.callback(lambda: calls.append(1))
        return {"y": w @ x}

    w = jnp.asarray(np.random.default_rng(1).normal(size=(2, 4)), jnp.float32)
    x = jnp.asarray(np.random.default_rng(2).normal(size=(5, 4)), jnp.float32)
    acting = jnp.array([False, True, False, False, True])
    axes = (None, 0)
    f = jax.jit(over_episodes(plan, axes, 2))
    y = np.asarray(jax.block_until_ready(f(w, x, acting))["y"])
    np.testing.assert_allclose(y[[1, 4]], np.asarray(x)[[1, 4]] @ np.asarray(w).T, rtol=1e-6, atol=1e-6)
    assert not y[[0, 2, 3]].any()  # both chunks of finished episodes were skipped
    assert len(calls) == 1  # one chunk (of two vmapped episodes) ran, not three
