"""Imagination: inverse-mapped rigid warps of object pixels, composited by height."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_clutter import geometry
from nets.imagine import imagine, target_pixels
from nets.testing import Shape, draw, iou

PX = geometry.PIXEL_SIZE_M
SIZE = 96
O = 4
ACTIVE = jnp.array([True, True, True, False])
SCENE = [Shape(30, 30, 0.4, (12, 6), 0.05), Shape(60, 64, 0.0, (9, 9), 0.03, "disc"),
         Shape(36, 44, -0.3, (8, 5), 0.04)]  # slot 2 overlaps slot 0 (and is lower)


@pytest.fixture(scope="module")
def imag():
    return jax.jit(imagine)


def _obs(shapes):
    return jax.tree.map(jnp.asarray, draw(shapes, SIZE))


def _deltas(*rows):
    d = np.zeros((O, 3), np.float32)
    for slot, (dr, dc, dyaw) in rows:
        d[slot] = (dr * PX, dc * PX, dyaw)
    return jnp.asarray(d)


def test_identity_is_exact(imag):
    obs = _obs(SCENE)
    out = imag(obs, obs.seg, jnp.zeros((O, 3)), ACTIVE)
    for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(obs)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert a.dtype == b.dtype


@pytest.mark.parametrize("motion", [(10.0, -7.0, 0.0), (0.0, 0.0, 0.5), (6.0, 9.0, -0.8)])
def test_known_motion_matches_the_truly_moved_shape(imag, motion):
    dr, dc, dyaw = motion
    shapes = [Shape(40, 40, 0.3, (14, 7), 0.05), Shape(62, 70, 0.0, (10, 10), 0.03, "disc")]
    obs = _obs(shapes)
    out = imag(obs, obs.seg, _deltas((0, motion), (1, (-dc, dr, 0.0))), ACTIVE)
    for slot, (m_r, m_c, m_y) in ((0, motion), (1, (-dc, dr, 0.0))):
        truth = shapes[slot].moved(m_r, m_c, m_y).mask(SIZE)
        got = np.asarray(out.seg) == slot + 1
        assert iou(got, truth) >= 0.9, (slot, iou(got, truth))
        # the moved pixels carry the object's own colour and height
        assert (np.asarray(out.depth)[got] == shapes[slot].height_m).all()
        assert (np.asarray(out.colour)[got] == geometry.TABLEAU10[slot]).all()
    assert (np.asarray(out.depth)[np.asarray(out.seg) == 0] == 0).all()  # background is table


def test_no_holes_under_rotation(imag):
    shapes = [Shape(48, 48, 0.0, (20, 12), 0.05)]
    obs = _obs(shapes)
    out = imag(obs, obs.seg, _deltas((0, (0.0, 0.0, 0.4))), ACTIVE)
    truth = shapes[0].moved(0, 0, 0.4).mask(SIZE)
    inner = shapes[0].moved(0, 0, 0.4)
    inner = Shape(inner.row, inner.col, inner.yaw_rad, (18, 10)).mask(SIZE)  # 2 px inside the edge
    assert (np.asarray(out.seg)[inner] == 1).all()
    assert iou(np.asarray(out.seg) == 1, truth) >= 0.9


def test_higher_object_wins_and_inactive_slots_vanish(imag):
    low = Shape(30, 30, 0.0, (6, 6), 0.02)
    high = Shape(30, 70, 0.0, (6, 6), 0.06)
    obs = _obs([low, high])
    # move the low box under the high one: the high one stays on top there
    out = imag(obs, obs.seg, _deltas((0, (0.0, 40.0, 0.0))), ACTIVE)
    seg = np.asarray(out.seg)
    assert (seg[high.mask(SIZE)] == 2).all()
    assert (seg[low.mask(SIZE)] == 0).all()  # it left; table behind it
    # and move it back out: it reappears whole
    out = imag(obs, obs.seg, _deltas((0, (0.0, 20.0, 0.0))), ACTIVE)
    seg = np.asarray(out.seg)
    assert (seg[low.moved(0, 20, 0).mask(SIZE) & ~high.mask(SIZE)] == 1).all()
    # an inactive slot is not drawn
    out = imag(obs, obs.seg, jnp.zeros((O, 3)), jnp.array([True, False, False, False]))
    assert (np.asarray(out.seg) != 2).all() and (np.asarray(out.depth)[high.mask(SIZE)] == 0).all()


def test_masks_input_and_vmap_over_candidates(imag):
    obs = _obs(SCENE)
    masks = obs.seg[None] == jnp.arange(1, O + 1)[:, None, None]
    d = _deltas((0, (5.0, 3.0, 0.2)), (1, (-4.0, 0.0, -0.1)))
    a = imag(obs, obs.seg, d, ACTIVE)
    b = imag(obs, masks, d, ACTIVE)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    ks = jnp.stack([jnp.zeros((O, 3)), d, 2 * d])
    batch = jax.jit(jax.vmap(imagine, in_axes=(None, None, 0, None)))(obs, obs.seg, ks, ACTIVE)
    assert batch.colour.shape == (3, SIZE, SIZE, 3)
    np.testing.assert_array_equal(batch.seg[1], a.seg)
    np.testing.assert_array_equal(batch.seg[0], obs.seg)


def test_cumulative_deltas_compose(imag):
    # moving twice about the current centroid == once by the summed delta about the first one
    shapes = [Shape(40, 40, 0.3, (14, 7), 0.05)]
    obs = _obs(shapes)
    d1 = _deltas((0, (6.0, -4.0, 0.3)))
    d2 = _deltas((0, (-3.0, 8.0, 0.4)))
    first = imag(obs, obs.seg, d1, ACTIVE)
    twice = imag(first, first.seg, d2, ACTIVE)
    once = imag(obs, obs.seg, d1 + d2, ACTIVE)
    assert iou(np.asarray(twice.seg) == 1, np.asarray(once.seg) == 1) > 0.9


def test_against_the_project_renderer():
    render = pytest.importorskip("mjx_clutter.render")
    from mjx_clutter.world import make_world

    world = make_world("tiny")  # slots: cube, cube, rect, cylinder
    poses = jnp.array([[0.45, -0.05, 0.3], [0.55, 0.06, 0.0], [0.50, -0.15, -0.6], [0.60, -0.02, 0.0]])
    active = jnp.ones(4, bool)
    colour = jnp.asarray(geometry.TABLEAU10[:4])
    rend = jax.jit(lambda p: render.render_planar(world, p, active, colour))
    before = rend(poses)
    delta = jnp.array([[0.02, 0.01, 0.5], [0.0, 0.0, 0.0], [-0.015, 0.01, 0.35], [0.0, -0.02, 0.0]])
    truth = rend(poses + delta)
    out = jax.jit(imagine)(before, before.seg, delta, active)
    for slot in range(4):
        got, want = np.asarray(out.seg) == slot + 1, np.asarray(truth.seg) == slot + 1
        assert want.sum() > 300
        assert iou(got, want) >= 0.9, (slot, iou(got, want))
    both = (np.asarray(out.seg) > 0) & (np.asarray(truth.seg) > 0)
    np.testing.assert_allclose(np.asarray(out.depth)[both], np.asarray(truth.depth)[both], atol=1e-3)


def test_target_pixels_count_the_imagined_target_in_a_window():
    """target_pixels equals the target's pixels in the whole imagined seg: moved, rotated, pushed
    under a higher object, partly off the image, gone (inactive)."""
    obs = _obs(SCENE)
    key = jax.random.key(3)
    full = jax.jit(jax.vmap(lambda d, t: jnp.sum(imagine(obs, obs.seg, d, ACTIVE).seg == t + 1), (0, None)))
    win = jax.jit(jax.vmap(lambda d, t: target_pixels(obs, obs.seg, d, ACTIVE, t, 40), (0, None)))
    for t in range(3):
        d = jax.random.normal(jax.random.fold_in(key, t), (256, O, 3)) * jnp.array([0.03, 0.03, 1.0])
        a, b = np.asarray(full(d, t)), np.asarray(win(d, t))
        np.testing.assert_array_equal(a, b)
        assert (a == 0).any() and (a > 0).any() and len(np.unique(a)) > 20
    assert int(win(jnp.zeros((1, O, 3)), 3)[0]) == 0  # an inactive slot has no pixels
    # a window smaller than the target counts only what it holds
    assert int(target_pixels(obs, obs.seg, jnp.zeros((O, 3)), ACTIVE, 0, 8)) < int(full(jnp.zeros((1, O, 3)), 0)[0])


def test_target_pixels_default_window_holds_the_longest_object():
    """At the default 96 px window the count is exact for an 11.2 cm box (the libraries' longest
    object) turned and pushed any way, under a higher neighbour; a 48 px window is not."""
    size = 224
    shapes = [Shape(112, 112, 0.785, (28, 7.5), 0.04), Shape(100, 130, 0.0, (12, 12), 0.06, "disc"),
              Shape(150, 80, -0.4, (10, 20), 0.03)]
    obs = jax.tree.map(jnp.asarray, draw(shapes, size))
    active = jnp.array([True, True, True, False])
    full = jax.jit(jax.vmap(lambda d: jnp.sum(imagine(obs, obs.seg, d, active).seg == 1)))
    count = lambda n: jax.jit(jax.vmap(lambda d: target_pixels(obs, obs.seg, d, active, 0, n)))
    d = jax.random.normal(jax.random.key(5), (256, O, 3)) * jnp.array([0.03, 0.03, 1.0])
    want = np.asarray(full(d))
    np.testing.assert_array_equal(np.asarray(count(96)(d)), want)
    assert (want > 0).all() and len(np.unique(want)) > 20
    assert (np.asarray(count(48)(d)) < want).any()
