"""The jax.numpy renderer against MuJoCo's own ray casting on random (also tilted) scenes."""

import jax
import mujoco
import numpy as np
import pytest

from mjx_clutter import geometry, render, scenes
from mjx_clutter.primitives import PrimitiveConfig
from mjx_clutter.sim_cpu import CpuBackend
from mjx_clutter.state import scene_to_state, stack
from mjx_clutter.world import make_world


def mujoco_heightmap(world, qpos, size=geometry.IMAGE_SIZE):
    """Depth and slot segmentation by mj_multiRay straight down through every pixel centre."""
    m = world.push_model
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_forward(m, d)
    xy = geometry.pixel_centres_m(size).reshape(-1, 2).astype(np.float64)
    top = 0.5
    table = m.geom("table").id
    down = np.array([0.0, 0.0, -1.0])
    geomid = np.full(len(xy), -1, np.int32)
    dist = np.zeros(len(xy))
    gid = np.zeros(1, np.int32)
    for i, (x, y) in enumerate(xy):
        dist[i] = mujoco.mj_ray(m, d, np.array([x, y, top]), down, None, 1, -1, gid)
        geomid[i] = gid[0]
    depth = np.where(geomid >= 0, top - dist, 0.0)
    body = np.where(geomid >= 0, m.geom_bodyid[np.maximum(geomid, 0)], 0)
    names = [m.body(i).name for i in range(m.nbody)]
    slot_of_body = np.array([int(n[4:]) + 1 if n.startswith("slot") else 0 for n in names])
    seg = np.where((geomid >= 0) & (geomid != table), slot_of_body[body], 0)
    depth = np.where(seg > 0, depth, 0.0)
    return depth.reshape(size, size), seg.reshape(size, size)


@pytest.fixture(scope="module")
def random_states():
    w = make_world("vft-10")
    keys = jax.random.split(jax.random.key(3), 4)
    flat = [scenes.random_drop_scene(k, w, 8) for k in keys[:2]]
    tilted = [scenes.random_drop_scene(k, w, 8, random_orientation=True) for k in keys[2:]]
    st = stack([scene_to_state(w, s) for s in flat + tilted])
    cpu = CpuBackend(w, PrimitiveConfig(settle_max_steps=300))
    return w, cpu.settle(st)


def test_renderer_matches_mujoco_ray_casting(random_states):
    w, st = random_states
    obs_fn = jax.jit(jax.vmap(lambda s: render.observe(w, s)))
    obs = obs_fn(jax.tree.map(np.asarray, st))
    tilted_seen = False
    for b in range(st.qpos.shape[0]):
        depth_ref, seg_ref = mujoco_heightmap(w, np.asarray(st.qpos[b], np.float64))
        seg, depth = np.asarray(obs.seg[b]), np.asarray(obs.depth[b])
        assert (seg_ref > 0).sum() > 1000  # the scene is in view
        seg_agree = (seg == seg_ref).mean()
        assert seg_agree >= 0.99, (b, seg_agree)
        both = (seg > 0) & (seg_ref > 0)
        assert (np.abs(depth - depth_ref)[both] < 1e-3).mean() >= 0.99
        colour = np.asarray(obs.colour[b])
        np.testing.assert_array_equal(colour[seg > 0], np.asarray(st.colour[b])[seg[seg > 0] - 1])
        assert (colour[seg == 0] == 0).all()
        tilt = np.asarray(geometry.tilt_from_quat(np.asarray(st.slot_qpos()[b])[:, 3:7]))
        tilted_seen |= bool((tilt[np.asarray(st.active[b])] > 0.3).any())
    assert tilted_seen  # random orientations did leave some object on its side


def test_render_is_jittable_and_vmappable_at_any_size(tiny_world):
    from conftest import place

    w = tiny_world
    st = scene_to_state(w, place(w, [("vft/cube", 0.5, 0.0, 0.0)]))
    small = render.observe(w, st, image_size=56, pixel_size_m=0.008)
    assert small.depth.shape == (56, 56)
    # a 45 mm cube at the centre covers about (45 / 8)^2 pixels and is 45 mm high
    assert abs(int((small.seg == 1).sum()) - 32) <= 8
    np.testing.assert_allclose(float(small.depth.max()), 0.045, atol=1e-4)
    masks = small.object_masks(w.num_slots)
    assert masks.shape == (w.num_slots, 56, 56) and int(masks[0].sum()) == int((small.seg == 1).sum())


def test_windowed_render_equals_whole_image(random_states):
    """Casting only the rays of each piece's window gives the whole image's rays' answer, also for
    tilted objects and for objects cut by (or beyond) the image's edges."""
    w, st = random_states
    st = jax.tree.map(np.asarray, st)
    qpos = np.array(st.qpos)
    shifted = qpos.copy()  # every object moved 21 cm along x and y: some cut by the edges, some past them
    xy = 7 * np.arange(w.num_slots)[:, None] + np.arange(2)  # slot qpos (x, y) addresses
    shifted[:, xy] += np.array([0.21, -0.21])
    both = jax.tree.map(lambda a, b: np.concatenate([a, b]), st, st.replace(qpos=shifted))
    win = jax.jit(jax.vmap(lambda s: render.observe(w, s, windowed=True)))(both)
    full = jax.jit(jax.vmap(lambda s: render.observe(w, s, windowed=False)))(both)
    assert render.piece_window_px(w) < geometry.IMAGE_SIZE
    seg_w, seg_f = np.asarray(win.seg), np.asarray(full.seg)
    cut = (seg_f[len(qpos):] > 0).any((1, 2))
    assert cut.all() and (seg_f[len(qpos):, 0, :] > 0).any() | (seg_f[len(qpos):, -1, :] > 0).any()
    # only rays that graze an edge (float32 rounding either way) may differ
    assert (seg_w == seg_f).mean() >= 0.9999
    assert (np.abs(np.asarray(win.depth) - np.asarray(full.depth)) < 1e-4).mean() >= 0.9999
