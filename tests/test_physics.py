"""Physics checks on the pool model: C engine properties, and MJX agreeing with the C engine."""

import math

import mujoco
import numpy as np
import pytest
from conftest import place

from mjx_clutter import sim
from mjx_clutter.primitives import PrimitiveConfig
from mjx_clutter.sim_cpu import CpuBackend
from mjx_clutter.state import scene_to_state, stack
from mjx_clutter.types import GraspAction, PushAction

B = 4  # every MJX call in the suite uses this batch, so each function compiles once


def states(world, layouts):
    return stack([scene_to_state(world, place(world, objs)) for objs in layouts])


def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def test_resting_objects_do_not_drift(tiny_world):
    w = tiny_world
    st = states(w, [[("vft/cube", 0.5, 0.0, 0.3), ("vft/rect", 0.6, 0.1, 1.0), ("vft/cylinder", 0.4, -0.1, 0.0)]])
    cpu = CpuBackend(w, PrimitiveConfig(settle_max_steps=200))  # 1 s
    out = cpu.settle(st)
    drift = np.linalg.norm(np.asarray(out.slot_qpos())[0, :, :3] - np.asarray(st.slot_qpos())[0, :, :3], axis=-1)
    active = np.asarray(st.active[0])
    assert drift[active].max() < 1e-3, drift
    assert drift[~active].max() < 1e-6  # parked slots float still


def test_push_moves_only_what_it_touches(cpu, tiny_world):
    w = tiny_world
    st = states(w, [[("vft/cube", 0.5, 0.0, 0.0), ("vft/cube", 0.56, 0.0, 0.0), ("vft/rect", 0.5, 0.15, 0.0)]])
    out = cpu.push(st, stack([PushAction.make([0.44, 0.0], 0.0)]))
    d = np.linalg.norm(np.asarray(out.poses())[0, :, :2] - np.asarray(st.poses())[0, :, :2], axis=-1)
    assert d[0] > 0.03 and d[1] > 0.03  # pushed directly, and through the first cube
    assert d[2] < 5e-4  # untouched
    # the pushed cube travels with the pusher: start 0.44 + r 0.01 + 0.074 = face at 0.524
    assert abs(float(out.poses()[0, 0, 0]) - (0.524 + 0.0225)) < 3e-3


def test_rotating_scene_and_push_rotates_outcome(cpu, tiny_world):
    """Isotropic friction: the elliptic cone makes the outcome frame-independent (pyramidal did not)."""
    w = tiny_world
    base = [("vft/cube", 0.50, 0.0, 0.3), ("vft/rect", 0.56, 0.02, 0.1), ("vft/cylinder", 0.5, 0.07, 0.0)]
    c = np.array([0.5, 0.0])
    thetas = [0.0, 0.4, math.pi / 4, 2.5]
    layouts, pushes = [], []
    for t in thetas:
        r = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
        layouts.append([(n, *(c + r @ (np.array([x, y]) - c)), yaw + t) for n, x, y, yaw in base])
        pushes.append(PushAction.make(c + r @ (np.array([0.44, -0.005]) - c), 0.1 + t))
    out = cpu.push(states(w, layouts), stack(pushes))
    poses = np.asarray(out.poses())
    act = np.asarray(out.active[0])
    moved = np.linalg.norm(poses[0, act, :2] - np.asarray(states(w, layouts[:1]).poses())[0, act, :2], axis=-1)
    assert moved.max() > 0.02
    for i, t in enumerate(thetas):
        r = np.array([[math.cos(-t), -math.sin(-t)], [math.sin(-t), math.cos(-t)]])
        back = (poses[i, act, :2] - c) @ r.T + c
        assert np.abs(back - poses[0, act, :2]).max() < 2e-3, t
        assert np.degrees(np.abs(wrap(poses[i, act, 2] - t - poses[0, act, 2]))).max() < 2.0, t


def test_no_interpenetration_after_cluttered_push(cpu, tiny_world):
    w = tiny_world
    st = states(w, [[("vft/cube", 0.50, 0.0, 0.2), ("vft/cube", 0.55, 0.01, -0.3), ("vft/rect", 0.6, -0.02, 1.2),
                     ("vft/cylinder", 0.53, 0.06, 0.0)]])
    out = cpu.push(st, stack([PushAction.make([0.43, 0.01], 0.05)]))
    m = w.push_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(out.qpos[0])
    mujoco.mj_forward(m, d)
    assert d.ncon > 0
    assert min(d.contact[i].dist for i in range(d.ncon)) > -2e-3
    z = np.asarray(out.slot_qpos())[0, :, 2]
    assert (z[np.asarray(out.active[0])] > 0.015).all()


def test_grasp_cube_succeeds_and_empty_table_fails(cpu, tiny_world):
    w = tiny_world
    layout = [("vft/cube", 0.5, 0.0, 0.3), ("vft/rect", 0.62, 0.1, 0.0)]
    st = states(w, [layout] * 3)
    g = stack([GraspAction.make([0.5, 0.0], 0.3, 0.005), GraspAction.make([0.5, 0.0], 0.3 + math.pi / 4, 0.005),
               GraspAction.make([0.4, -0.1], 0.0, 0.005)])
    out, success, slot = cpu.grasp(st, g)
    assert list(success) == [True, False, False] or list(success) == [True, True, False]
    assert slot[0] == 0 and not out.active[0, 0] and out.active[0, 2]
    assert slot[2] == -1 and out.active[2].sum() == 2


@pytest.fixture(scope="module")
def parity_cases(tiny_world):
    """Well-conditioned pushes: no centred push on a round or symmetric face, whose turn direction
    is decided by rounding in any engine."""
    w = tiny_world
    layouts = [
        [("vft/cube", 0.5, 0.0, 0.0), ("vft/rect", 0.6, 0.1, 0.5)],
        [("vft/cube", 0.5, 0.0, 0.0), ("vft/cube", 0.551, 0.0, 0.0)],
        [("vft/rect", 0.5, 0.0, 0.0), ("vft/cube", 0.45, 0.1, 0.3)],
        [("vft/cube", 0.5, 0.0, 0.2), ("vft/cylinder", 0.6, -0.05, 0.0), ("vft/rect", 0.4, 0.1, 1.0)],
    ]
    pushes = [PushAction.make([0.44, 0.0], 0.0), PushAction.make([0.44, 0.0], 0.0),
              PushAction.make([0.512, -0.08], math.pi / 2), PushAction.make([0.5, 0.07], -math.pi / 2)]
    return states(w, layouts), stack(pushes)


def test_mjx_push_agrees_with_c_engine(cpu, tiny_world, parity_cases):
    st, act = parity_cases
    push_fn, _, _ = sim.batched(tiny_world)
    m_out = push_fn(st, act)
    c_out = cpu.push(st, act)
    assert np.asarray(m_out.ok).all() and np.asarray(c_out.ok).all()
    act_mask = np.asarray(st.active)
    dpos = np.linalg.norm(np.asarray(m_out.poses())[..., :2] - np.asarray(c_out.poses())[..., :2], axis=-1)
    dyaw = np.degrees(np.abs(wrap(np.asarray(m_out.poses())[..., 2] - np.asarray(c_out.poses())[..., 2])))
    moved = np.linalg.norm(np.asarray(c_out.poses())[..., :2] - np.asarray(st.poses())[..., :2], axis=-1)
    assert moved[act_mask].max() > 0.03
    assert dpos[act_mask].max() < 2e-3, dpos
    assert dyaw[act_mask].max() < 2.0, dyaw


def test_nan_is_flagged_not_passed_on(tiny_world):
    w = tiny_world
    st = states(w, [[("vft/cube", 0.5, 0.0, 0.0)]] * B)
    bad = st.replace(qvel=st.qvel.at[1, 0].set(np.nan))
    push_fn, _, _ = sim.batched(w)
    act = stack([PushAction.make([0.44, 0.0], 0.0)] * B)
    out = push_fn(bad, act)
    ok = np.asarray(out.ok)
    assert ok[0] and not ok[1] and ok[2]
    assert np.isfinite(np.asarray(out.qpos)).all()  # the bad sample keeps its last good state


def test_grasp_removal_takes_the_rider_or_the_grasped_object(cpu, tiny_world):
    """A cube lying on a rect's end, the rect grasped at its other end: "lifted" takes the rect
    (the cube falls back onto the table), "highest" (DIPN's and VPG's rule) takes the cube and
    drops the rect back."""
    from mjx_clutter import geometry, scenes
    from mjx_clutter import objects as objlib

    w = tiny_world
    h = objlib.get("vft/rect").half_height_m
    rows = [dict(name=n, colour=geometry.TABLEAU10[i], pos_m=np.array(p), quat=np.asarray(geometry.quat_from_yaw(0.0)),
                 line=i, index=i)
            for i, (n, p) in enumerate([("vft/rect", (0.5, 0.0, h)), ("vft/cube", (0.5, 0.025, 3 * h + 1e-3))])]
    st = cpu.settle(stack([scene_to_state(w, scenes.scene_from_objects(w, rows, -1))]))
    z = np.asarray(st.slot_qpos())[0, :, 2]
    rect, cube = int(np.argmin(np.where(st.active[0], z, np.inf))), int(np.argmax(np.where(st.active[0], z, -np.inf)))
    assert z[cube] > z[rect] + 0.04  # the cube rests on the rect
    grasp = stack([GraspAction.make([0.5, -0.025], 0.0, 0.005)])
    _, ok, slot = cpu.grasp(st, grasp)
    assert ok[0] and slot[0] == rect
    highest = CpuBackend(w, PrimitiveConfig(grasp_removal="highest"))
    try:
        out, ok, slot = highest.grasp(st, grasp)
    finally:
        highest.close()
    assert ok[0] and slot[0] == cube
    assert out.active[0, rect] and not out.active[0, cube]
    back = np.asarray(out.slot_qpos())[0, rect, :3]
    assert abs(back[2] - h) < 3e-3 and np.linalg.norm(back[:2] - [0.5, 0.0]) < 0.02  # fell back in place


def test_grasp_removal_is_checked():
    with pytest.raises(ValueError, match="grasp_removal 'top'"):
        PrimitiveConfig(grasp_removal="top")


def test_a_toppled_cylinder_rolls_to_a_stop(tiny_world):
    """A cylinder lying on its side, sent off at 0.3 m/s: with the table's rolling friction (VFT's
    0.001 m) it rests within the 1 s settle, and the settle stops once all is still; without it
    (before 2026-12-24) it is still rolling a second later: into the next action, or off the table."""
    import dataclasses

    from mjx_clutter.world import make_world

    def roll(world):
        st = states(world, [[("vft/cylinder", 0.45, 0.0, 0.0)]])
        o = world.num_slots
        i = int(np.flatnonzero(np.asarray(st.active[0]))[0])
        qpos, qvel = np.array(st.qpos), np.array(st.qvel)
        qpos[0, 7 * i + 2: 7 * i + 7] = [0.022, math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0]  # on its side
        qvel[0, 6 * i: 6 * i + 6] = [0.3, 0.0, 0.0, 0.0, 0.0, 0.0]  # across its axis
        cpu = CpuBackend(world, PrimitiveConfig())
        out = cpu.settle(st.replace(qpos=qpos, qvel=qvel))
        v = np.linalg.norm(np.asarray(out.qvel)[0, 6 * i: 6 * i + 3])
        return v, float(np.asarray(out.qpos)[0, 7 * i] - 0.45), o

    v, dx, _ = roll(tiny_world)
    assert tiny_world.physics.rolling_friction_m == 0.001
    assert v < PrimitiveConfig.settle_speed_m_s and 0.02 < dx < 0.15, (v, dx)
    v0, dx0, _ = roll(make_world("tiny", dataclasses.replace(tiny_world.physics, rolling_friction_m=0.0)))
    assert v0 > 0.02 and dx0 > dx, (v0, dx0)  # 0.054 m/s after 1 s
