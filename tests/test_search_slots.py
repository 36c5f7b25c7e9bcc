"""Planning on the occupied slots only (search.slots): the same plans as on every slot."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_clutter import geometry
from mjx_clutter.push_candidates import vft_config
from mjx_clutter.types import Obs
from search.planners import (
    PlannerHParams,
    make_dipn_planner,
    make_grasp_only_planner,
    make_one_step_retrieval_planner,
    make_random_push_planner,
    make_vft_planner,
)
from search.slots import compact_order, compact_target, expand_slot_axis, relabel, with_compact_slots
from search.testing import stub_nets
from search.tree import SearchConfig

H = geometry.IMAGE_SIZE
O = 6
K = 16
NETS = stub_nets(O, num_rotations=4)
UNSHUFFLED = vft_config(shuffle=False)  # the candidate pool is laid out per slot: keep its order fixed


def test_order_relabel_target_and_back():
    active = jnp.asarray([False, True, False, True, True, False])
    order = compact_order(active, 4)
    np.testing.assert_array_equal(order, [1, 3, 4, 0])  # active first, then inactive, each in slot order
    seg = jnp.asarray([[0, 2, 4], [5, 1, 6]], jnp.int32)  # slot + 1
    np.testing.assert_array_equal(relabel(seg, order, O), [[0, 1, 2], [3, 4, 0]])  # slot 5 is not kept
    assert int(compact_target(jnp.int32(3), order)) == 1
    assert int(compact_target(jnp.int32(5), order)) == -1  # not kept
    assert int(compact_target(jnp.int32(-1), order)) == -1  # no target
    back = expand_slot_axis(jnp.asarray([[1.0, 2.0, 3.0, 4.0]]), order, O, -1)
    np.testing.assert_array_equal(back, [[4.0, 1.0, 0.0, 2.0, 3.0, 0.0]])


def _scene():
    """Three boxes in slots 1, 3 and 4 of 6 (the target in slot 3, hemmed in by the other two)."""
    seg = np.zeros((H, H), np.int32)
    depth = np.zeros((H, H), np.float32)
    colour = np.zeros((H, H, 3), np.uint8)
    for slot, r0, c0 in ((3, 100, 100), (1, 100, 125), (4, 125, 100)):
        seg[r0:r0 + 25, c0:c0 + 25] = slot + 1
        depth[r0:r0 + 25, c0:c0 + 25] = 0.05
        colour[r0:r0 + 25, c0:c0 + 25] = geometry.TABLEAU10[slot]
    active = jnp.isin(jnp.arange(O), jnp.asarray([1, 3, 4]))
    return Obs(colour=jnp.asarray(colour), depth=jnp.asarray(depth), seg=jnp.asarray(seg)), active


@functools.cache
def _planner(name):
    return dict(
        vft=lambda: make_vft_planner(NETS, K, SearchConfig(num_iterations=6, max_depth=3), candidate_config=UNSHUFFLED),
        dipn=lambda: make_dipn_planner(NETS, K),
        one_step=lambda: make_one_step_retrieval_planner(NETS, K, candidate_config=UNSHUFFLED),
        grasp_only=lambda: make_grasp_only_planner(NETS),
        random=lambda: make_random_push_planner(NETS, K, candidate_config=UNSHUFFLED),
    )[name]()


@pytest.mark.parametrize("name", ["vft", "dipn", "one_step", "grasp_only", "random"])
def test_compacted_planner_plans_as_on_every_slot(name):
    obs, active = _scene()
    plan = _planner(name)
    hp = PlannerHParams.dipn(grasp_q_threshold=2.0) if name == "dipn" else PlannerHParams.vft(grasp_q_threshold=2.0)
    args = (None, jax.random.key(3), obs, active, jnp.int32(3), hp)
    full = jax.jit(plan)(*args)
    small = jax.jit(with_compact_slots(plan, 3))(*args)
    assert int(full.kind) == int(small.kind)
    acts = lambda out: jax.tree.leaves((out.push, out.grasp, out.q))
    for a, b in zip(acts(full), acts(small)):
        np.testing.assert_allclose(a, b, atol=1e-6)
    if name != "grasp_only":
        assert int(full.kind) == 1  # it pushed: the comparison covered a push, not only the grasp
    fa, fb = full.info.get("foresight"), small.info.get("foresight")
    assert (fa is None) == (fb is None) == (name in ("grasp_only", "random"))
    if fa is not None:
        assert fb["delta"].shape == fa["delta"].shape and fb["active"].shape == fa["active"].shape
        np.testing.assert_array_equal(fa["child"], fb["child"])
        np.testing.assert_allclose(fa["delta"], fb["delta"], atol=1e-6)
        np.testing.assert_array_equal(fa["active"], fb["active"])
        assert float(jnp.abs(fa["delta"]).max()) > 0  # something was predicted to move


def test_compacting_to_every_slot_is_the_plan_itself():
    obs, active = _scene()
    plan = _planner("one_step")
    args = (None, jax.random.key(0), obs, active, jnp.int32(3), PlannerHParams.vft(grasp_q_threshold=2.0))
    a, b = jax.jit(plan)(*args), jax.jit(with_compact_slots(plan, O))(*args)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)


def test_bad_slot_count():
    with pytest.raises(ValueError, match="num_slots must be >= 1"):
        with_compact_slots(_planner("grasp_only"), 0)
