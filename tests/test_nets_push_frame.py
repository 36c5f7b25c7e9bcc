"""The canonical push frame: start -> (40, 112), push -> +row, deltas back to the world."""

import jax
import jax.numpy as jnp
import numpy as np

from mjx_clutter import geometry
from mjx_clutter.types import PushAction
from nets.push_frame import frame_to_world_deltas, make_push_frame, world_to_frame_deltas


def _push(start_px, angle, length=0.074):
    return PushAction.make(geometry.pixel_to_world(jnp.asarray(start_px, jnp.float32)), angle, length)


def test_start_and_direction_map_to_the_canonical_push():
    for angle in (0.0, 0.4, np.pi / 2, -2.5):
        f = make_push_frame(_push((100.0, 60.0), angle))
        np.testing.assert_allclose(f.to_frame(jnp.array([100.0, 60.0])), [40.0, 112.0], atol=1e-4)
        ahead = jnp.array([100.0 + 10 * np.cos(angle), 60.0 + 10 * np.sin(angle)])
        np.testing.assert_allclose(f.to_frame(ahead), [50.0, 112.0], atol=1e-4)
        p = jnp.array([[3.0, 7.0], [150.0, 20.5]])
        np.testing.assert_allclose(f.from_frame(f.to_frame(p)), p, atol=1e-4)
        np.testing.assert_allclose(f.length_px, 37.0, atol=1e-4)
        np.testing.assert_allclose(f.action_vector(), [40.0, 112.0, 77.0, 112.0], atol=1e-4)


def test_warp_shows_the_scene_in_the_frame():
    img = np.zeros((224, 224), np.float32)
    img[120, 60] = 1.0  # 20 px ahead of a push from (100, 60) along +x (+row)
    img[100, 75] = 2.0  # 15 px to the push's left (+col = +y)
    f = make_push_frame(_push((100.0, 60.0), 0.0))
    w = np.asarray(f.warp(jnp.asarray(img), 224))
    assert w[60, 112] == 1.0 and w[40, 127] == 2.0
    g = make_push_frame(_push((100.0, 60.0), np.pi / 2))  # push along +y: (100, 75) is ahead
    w = np.asarray(g.warp(jnp.asarray(img), 224))
    assert w[55, 112] == 2.0


def test_world_frame_delta_round_trip_and_direction():
    f = make_push_frame(_push((100.0, 60.0), np.deg2rad(30.0)))
    d_frame = jnp.array([[10.0, 0.0, 15.0], [0.0, 5.0, -170.0]])
    d_world = frame_to_world_deltas(f, d_frame)
    # 10 px along the push = 2 cm along (cos 30, sin 30); a frame rotation is a world rotation
    np.testing.assert_allclose(d_world[0], [0.02 * np.cos(np.pi / 6), 0.02 * np.sin(np.pi / 6),
                                            np.deg2rad(15.0)], atol=1e-6)
    # +col in the frame is 90 deg counter-clockwise (towards +y) of the push
    np.testing.assert_allclose(d_world[1, :2], [-0.01 * np.sin(np.pi / 6), 0.01 * np.cos(np.pi / 6)], atol=1e-6)
    np.testing.assert_allclose(world_to_frame_deltas(f, d_world), d_frame, atol=1e-4)
    # yaw is wrapped to (-180, 180]
    wrapped = world_to_frame_deltas(f, jnp.array([0.0, 0.0, np.deg2rad(190.0)]))
    np.testing.assert_allclose(wrapped[2], -170.0, atol=1e-3)


def test_vmaps_over_pushes():
    pushes = jax.vmap(lambda a: _push((100.0, 60.0), a))(jnp.linspace(0, 3, 5))
    frames = jax.vmap(make_push_frame)(pushes)
    out = jax.vmap(lambda f: f.to_frame(jnp.array([100.0, 60.0])))(frames)
    np.testing.assert_allclose(out, np.tile([40.0, 112.0], (5, 1)), atol=1e-4)
