"""Failed-grasp memory (search/grasp_memory.py): the mask it keeps and what planners see."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from mjx_clutter import geometry
from mjx_clutter.types import Obs
from search.grasp_memory import (
    GraspMemoryConfig,
    MemoryParams,
    update_avoid,
    update_q_cap,
    with_grasp_memory,
)
from search.planners import PlannerHParams, make_grasp_only_planner
from search.testing import stub_nets

H = geometry.IMAGE_SIZE
R = 16


def _xy(row, col):
    return np.asarray(geometry.pixel_to_world(jnp.array([row, col], jnp.float32)))


def test_update_avoid_marks_a_disc_at_the_rotation_its_neighbours_and_twins():
    avoid = np.zeros((2, R, H, H), bool)
    xy = np.stack([_xy(100, 120), _xy(0, 0)])
    angle = np.array([3 * 2 * math.pi / R, 0.0])
    cfg = GraspMemoryConfig(radius_px=5, rotation_window=1)
    out = update_avoid(avoid, np.array([True, False]), np.array([False, False]), xy, angle, cfg)
    assert not out[1].any()  # episode 1 did nothing to remember
    blocked = sorted(np.flatnonzero(out[0].any((1, 2))))
    assert blocked == [2, 3, 4, 10, 11, 12]  # k = 3 +- 1 and the same jaw axis turned by pi
    assert out[0, 3, 100, 125] and out[0, 3, 105, 120] and not out[0, 3, 100, 126]
    assert out[0, 3].sum() == sum(1 for r in range(H) for c in range(H) if (r - 100) ** 2 + (c - 120) ** 2 <= 25)
    # a second failure adds; anything else forgets
    more = update_avoid(out, np.array([True, False]), np.array([False, False]), np.stack([_xy(30, 30), xy[1]]),
                        angle, cfg)
    assert more[0, 3, 100, 120] and more[0, 3, 30, 30]
    assert not update_avoid(more, np.array([False, False]), np.array([True, False]), xy, angle, cfg)[0].any()


def test_planners_never_grasp_where_the_memory_blocks():
    """Grasp-only with the memory: blocking the whole map but one rotation's right half moves the
    argmax there, and the same planner without blocks picks what the plain planner picks."""
    nets = stub_nets(3, num_rotations=4)
    obs = Obs(jnp.zeros((H, H, 3), jnp.uint8), jnp.zeros((H, H)).at[60:90, 40:200].set(0.04),
              jnp.zeros((H, H), jnp.int32).at[60:90, 40:200].set(1))
    active = jnp.array([True, False, False])
    hp = PlannerHParams.vft()
    plain = jax.jit(make_grasp_only_planner(nets, target_focused=False))(None, jax.random.key(0), obs, active, 0, hp)
    plan = jax.jit(make_grasp_only_planner(with_grasp_memory(nets), target_focused=False))
    none = plan(MemoryParams(None, jnp.zeros((4, H, H), bool)), jax.random.key(0), obs, active, 0, hp)
    np.testing.assert_allclose(np.asarray(none.grasp.xy_m), np.asarray(plain.grasp.xy_m))
    avoid = jnp.ones((4, H, H), bool).at[2, :, 150:].set(False)
    out = plan(MemoryParams(None, avoid), jax.random.key(0), obs, active, 0, hp)
    rc = np.asarray(geometry.world_to_pixel(out.grasp.xy_m))
    assert rc[1] >= 149.5 and abs(float(out.grasp.angle_rad) - 2 * 2 * math.pi / 4) < 1e-5


def test_q_cap_keeps_the_highest_failed_q_until_the_scene_changes():
    cap = np.full(3, -np.inf, np.float32)
    cap = update_q_cap(cap, np.array([True, False, True]), np.array([False, True, False]), np.array([1.1, 2.0, 0.9]))
    np.testing.assert_array_equal(cap, np.array([1.1, -np.inf, 0.9], np.float32))
    cap = update_q_cap(cap, np.array([True, False, False]), np.array([False, False, True]), np.array([0.95, 0, 0]))
    np.testing.assert_array_equal(cap, np.array([1.1, -np.inf, -np.inf], np.float32))  # the highest stays


def test_q_cap_drops_grasps_no_surer_than_one_that_failed():
    """With a Q cap, the map keeps only grasps scored above it: the argmax moves to them, and a
    map with none left scores 0 everywhere (a planner then pushes instead of grasping)."""
    nets = stub_nets(3, num_rotations=4)
    obs = Obs(jnp.zeros((H, H, 3), jnp.uint8), jnp.zeros((H, H)).at[60:90, 40:200].set(0.04),
              jnp.zeros((H, H), jnp.int32).at[60:90, 40:200].set(1))
    q = np.asarray(nets.grasp_q_fn(None, obs))
    memory = with_grasp_memory(nets)
    none = jnp.zeros((4, H, H), bool)
    np.testing.assert_array_equal(np.asarray(memory.grasp_q_fn(MemoryParams(None, none), obs)), q)
    cap = float(np.quantile(q, 0.9))
    got = np.asarray(memory.grasp_q_fn(MemoryParams(None, none, jnp.float32(cap)), obs))
    np.testing.assert_array_equal(got, np.where(q <= cap, 0.0, q))
    assert (got > cap).any()
    assert not np.asarray(memory.grasp_q_fn(MemoryParams(None, none, jnp.float32(q.max())), obs)).any()

