"""MJX grasp against the C engine, in a file of its own: its compile (minutes on 2 CPU cores with
a cold cache) then runs on a second pytest-xdist worker beside the MJX push compile of
test_physics.py."""

import math

import numpy as np
from test_physics import B, states

from mjx_clutter import sim
from mjx_clutter.state import stack
from mjx_clutter.types import GraspAction


def test_mjx_grasp_agrees_with_c_engine(cpu, tiny_world):
    w = tiny_world
    layout = [("vft/cube", 0.5, 0.0, 0.3), ("vft/rect", 0.62, 0.1, 0.0)]
    st = states(w, [layout] * B)
    g = stack([GraspAction.make([0.5, 0.0], 0.3, 0.005), GraspAction.make([0.62, 0.1], 0.0, 0.005),
               GraspAction.make([0.4, -0.1], 0.0, 0.005), GraspAction.make([0.62, 0.1], math.pi / 2, 0.005)])
    _, grasp_fn, _ = sim.batched(w)
    m_out, m_succ, m_slot = grasp_fn(st, g)
    c_out, c_succ, c_slot = cpu.grasp(st, g)
    np.testing.assert_array_equal(np.asarray(m_succ), c_succ)
    np.testing.assert_array_equal(np.asarray(m_slot), c_slot)
    np.testing.assert_array_equal(np.asarray(m_out.active), np.asarray(c_out.active))  # the same slot left
    assert list(c_succ[:3]) == [True, True, False]  # the rect across its 4.5 cm width
