"""The MJX broad phase (mjx_clutter.collision): box separations, caps, and no touching pair lost."""

import math

import jax
import jax.numpy as jnp
import numpy as np
from conftest import place

from mjx_clutter import collision
from mjx_clutter._mjx import collision_driver as cd
from mjx_clutter._mjx import mjx
from mjx_clutter.state import scene_to_state
from mjx_clutter.world import POOLS, PhysicsConfig, make_world


def _rot_z(t):
    c, s = math.cos(t), math.sin(t)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_obb_separation_hand_cases():
    eye, half = jnp.eye(3), jnp.array([1.0, 1.0, 1.0])
    sep = lambda p2, m2=eye, h2=half: float(collision.obb_separation(jnp.zeros(3), eye, half, jnp.asarray(p2), m2, h2))
    assert abs(sep([3.0, 0, 0]) - 1.0) < 1e-6  # faces 1 apart
    assert abs(sep([1.5, 0, 0]) + 0.5) < 1e-6  # overlapping by 0.5
    assert abs(sep([3.0, 3.0, 0]) - 1.0) < 1e-6  # diagonal neighbour: separated along x (and y) by 1
    # a cube turned 45 deg about z: its corner reaches sqrt(2) towards the first cube
    assert abs(sep([3.0, 0, 0], _rot_z(math.pi / 4)) - (2.0 - math.sqrt(2))) < 1e-5
    # an edge-edge case (axes from cross products): a box on the z=x diagonal, turned 45 deg about y
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    rot_y = jnp.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    assert sep([0, 0, 0.5], rot_y) < 0


def test_group_caps_follow_the_neighbour_rule():
    world = make_world(POOLS["vft-10"], PhysicsConfig(broadphase_neighbours=6))
    groups = cd._geom_groups(world.push_model)
    caps = world.pair_caps("push")
    for key, cap in caps.items():
        g = np.asarray(groups[key])[:, :2]
        n1, n2, n = len(set(g[:, 0])), len(set(g[:, 1])), len(set(g.ravel()))
        assert cap <= len(g)
        if key.types[0] == key.types[1] and key.data_ids[0] == key.data_ids[1]:
            assert len(g) <= n * (n - 1) // 2 and cap == min(len(g), math.ceil(n * 6 / 2))
        else:
            assert len(g) <= n1 * n2 and cap == min(len(g), min(n1, n2) * 6)
    assert all(not set(k.types) & cd._GEOM_NO_BROADPHASE for k in caps)  # the table is never culled
    assert world.pair_caps("push") is caps  # computed once per world
    assert make_world(POOLS["vft-10"], PhysicsConfig(broadphase_neighbours=0)).pair_caps("push") is None


def _contacts(world, caps, scene):
    m = world.mjx_model("push")
    s = scene_to_state(world, scene)

    def run(qpos):
        d = mjx.kinematics(m, mjx.make_data(m).replace(qpos=qpos))
        d = cd.collision(m, d) if caps is None else collision.collision(m, d, caps)
        c = d._impl.contact
        return c.dist, c.geom

    dist, geom = jax.jit(run)(s.qpos)
    touching = np.asarray(dist) < 1e-4
    pairs, dists = np.asarray(geom)[touching], np.asarray(dist)[touching]
    return {(int(a), int(b), round(float(x), 5)) for (a, b), x in zip(pairs, dists)}


def test_tight_caps_keep_every_touching_pair():
    """One partner per geom: the pairs kept are exactly the touching ones, as with no culling."""
    physics = PhysicsConfig(broadphase_neighbours=1, max_geom_pairs=-1, max_contact_points=-1)
    world = make_world(POOLS["tiny"], physics)
    caps = world.pair_caps("push")
    assert any(cap < len(cd._geom_groups(world.push_model)[k]) for k, cap in caps.items())  # culling happens
    # cube 0 leans on the cylinder; cube 1 and the rect lie apart from everything
    scene = place(world, [("vft/cube", 0.45, 0.0, 0.0), ("vft/cube", 0.62, 0.15, 0.3),
                          ("vft/rect", 0.62, -0.15, 1.0), ("vft/cylinder", 0.45 + 0.0225 + 0.0219, 0.0, 0.0)])
    culled, full = _contacts(world, caps, scene), _contacts(world, None, scene)
    assert full == culled
    slot_geoms = {world.push_model.body_geomadr[world.push_model.body(f"slot{i}").id] for i in (0, 3)}
    assert any(a in slot_geoms and b in slot_geoms for a, b, _ in full)  # the cube-cylinder contact is there
