"""Push-candidate sampler on hand-drawn segmentation images."""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np

from mjx_clutter import geometry
from mjx_clutter.push_candidates import dipn_config, num_raw_candidates, sample_push_candidates, vft_config
from mjx_clutter.types import Obs, PushAction

H = geometry.IMAGE_SIZE
O = 3
K = 48


def _scene(boxes, active=(True, True, True)):
    """boxes: list of (slot, r0, r1, c0, c1, height_m) rectangles drawn in order."""
    seg = np.zeros((H, H), np.int32)
    depth = np.zeros((H, H), np.float32)
    for slot, r0, r1, c0, c1, z in boxes:
        seg[r0:r1, c0:c1] = slot + 1
        depth[r0:r1, c0:c1] = z
    obs = Obs(colour=jnp.zeros((H, H, 3), jnp.uint8), depth=jnp.asarray(depth), seg=jnp.asarray(seg))
    return obs, jnp.asarray(active)


@functools.cache
def _sampler(k=K, with_prev=False, with_target=False):
    def f(key, obs, active, cfg, prev=None, target=None):
        return sample_push_candidates(key, obs, active, k, cfg, prev_push=prev, target_slot=target)

    return jax.jit(f)


BOX = (0, 100, 125, 90, 140, 0.05)  # 25 x 50 px (5 x 10 cm) block, centre (112, 114.5)


def _px(p: PushAction):
    return np.asarray(geometry.world_to_pixel(p.start_xy_m))


def test_single_box_points_at_centre_and_starts_clear():
    obs, active = _scene([BOX], (True, False, False))
    for cfg in (vft_config(), dipn_config()):
        pushes, valid, slot = _sampler()(jax.random.key(0), obs, active, cfg)
        valid = np.asarray(valid)
        start = _px(pushes)[valid]
        d = np.asarray(pushes.direction)[valid]
        centre = np.array([112.0, 114.5])
        # the push line passes through the centre (perpendicular distance <= 1 px) ahead of the start
        rel = centre - start
        along = np.sum(rel * d, -1)
        perp = np.abs(rel[:, 0] * d[:, 1] - rel[:, 1] * d[:, 0])
        assert np.all(along > 0) and np.all(perp <= 1.0), (cfg.variant, perp)
        seg = np.asarray(obs.seg)
        dep = np.asarray(obs.depth)
        h = int(cfg.clearance_half_px)
        for r, c in np.round(start).astype(int):
            assert seg[r, c] == 0
            assert np.all(dep[r - h : r + h + 1, c - h : c + h + 1] <= 0.01)
        assert np.all(np.asarray(slot)[valid] == 0)
        assert np.all(np.asarray(slot)[~valid] == -1)
        np.testing.assert_allclose(np.asarray(pushes.length_m)[valid], cfg.push_length_m)
        n = valid.sum()
        if cfg.variant == "vft":
            assert n == 12  # 4 axis + 8 contour pushes (anchors: "eight additional actions")
            # axis pushes start 12 px beyond the farthest band pixel: rows 87 / 136, cols 78 / 152
            axis = np.round(start[:4]).astype(int).tolist()
            assert sorted(axis) == sorted([[136, 114], [87, 114], [112, 152], [112, 78]])
        else:
            assert 8 <= n <= 12  # anchors: ~10 for a 10 x 5 cm block


def test_blocked_starts_are_invalid():
    blocker = (1, 128, 150, 100, 130, 0.05)  # just below the box, covers the +x axis start (136, 114)
    obs, active = _scene([BOX, blocker], (True, True, False))
    pushes, valid, slot = _sampler()(jax.random.key(0), obs, active, vft_config())
    start = np.round(_px(pushes)).astype(int)
    valid = np.asarray(valid)
    dep = np.asarray(obs.depth)
    for (r, c), v in zip(start, valid):
        if v:
            assert np.all(dep[r - 5 : r + 6, c - 5 : c + 6] <= 0.01)
    box_starts = start[valid & (np.asarray(slot) == 0)].tolist()
    assert [136, 114] not in box_starts and [87, 114] in box_starts


def test_workspace_bounds():
    obs, active = _scene([(0, 2, 27, 100, 150, 0.05)], (True, False, False))
    pushes, valid, _ = _sampler()(jax.random.key(0), obs, active, vft_config())
    start = np.round(_px(pushes))[np.asarray(valid)]
    assert len(start) > 0
    assert np.all((start >= 5) & (start <= 219))


def test_inactive_and_tiny_slots_get_no_candidates():
    obs, active = _scene([BOX, (1, 30, 50, 30, 50, 0.05), (2, 180, 183, 180, 183, 0.05)], (True, False, True))
    pushes, valid, slot = _sampler()(jax.random.key(0), obs, active, vft_config())
    s = np.asarray(slot)[np.asarray(valid)]
    assert 0 in s and 1 not in s and 2 not in s  # slot 1 inactive, slot 2 has 9 px < 10


def test_priority_consecutive_push():
    obs, active = _scene([BOX], (True, False, False))
    cfg = vft_config()
    # previous push travelled along +x and ended 10 px above the box: continue through the box
    end_px = jnp.array([90.0, 114.5])
    start = geometry.pixel_to_world(end_px - jnp.array([37.0, 0.0]))
    prev = PushAction.make(start, 0.0)
    pushes, valid, slot = _sampler(with_prev=True)(jax.random.key(0), obs, active, cfg, prev)
    assert bool(valid[0]) and int(slot[0]) == 0
    np.testing.assert_allclose(float(pushes.angle_rad[0]), 0.0, atol=1e-6)
    assert np.round(_px(pushes)[0]).tolist() == [88.0, 114.0]  # farthest upstream row 100, +12
    # previous push ended far away: no priority push (first candidate is an axis push)
    far = PushAction.make(geometry.pixel_to_world(jnp.array([20.0, 20.0])), 0.0)
    pushes2, valid2, _ = _sampler(with_prev=True)(jax.random.key(0), obs, active, cfg, far)
    assert int(np.asarray(valid2).sum()) == 12
    assert int(np.asarray(valid).sum()) == 13


def test_target_first_and_fixed_k():
    obs, active = _scene([BOX, (1, 160, 185, 40, 65, 0.05)], (True, True, False))
    pushes, valid, slot = _sampler(with_target=True)(jax.random.key(1), obs, active, vft_config(), None, 1)
    s = np.asarray(slot)[np.asarray(valid)]
    # groups: axis pushes (target's 4 first), then contour pushes (target's first)
    assert s[:4].tolist() == [1, 1, 1, 1] and s[4:8].tolist() == [0, 0, 0, 0]
    assert s[8] == 1
    # truncation: K = 6 keeps 6 valid ones; K > pool pads with invalid entries
    p6, v6, _ = _sampler(k=6)(jax.random.key(0), obs, active, vft_config())
    assert np.asarray(v6).all() and p6.start_xy_m.shape == (6, 2)
    big = num_raw_candidates(O, vft_config()) + 5
    pb, vb, sb = _sampler(k=big)(jax.random.key(0), obs, active, vft_config())
    assert pb.angle_rad.shape == (big,) and int(np.asarray(vb).sum()) == int(np.asarray(valid).sum())


def test_jit_vmap_and_no_retrace():
    def f(key, obs, active, cfg):
        return sample_push_candidates(key, obs, active, 16, cfg)

    fn = jax.jit(chex.assert_max_traces(f, n=1))
    obs1, active = _scene([BOX], (True, False, False))
    obs2, _ = _scene([(0, 50, 80, 50, 70, 0.04)], (True, False, False))
    cfg = vft_config()
    out1 = fn(jax.random.key(0), obs1, active, cfg)
    out2 = fn(jax.random.key(1), obs2, active, cfg)
    fn(jax.random.key(2), obs1, active, vft_config(start_offset_px=14.0))  # traced float: no retrace
    batch = jax.tree.map(lambda a, b: jnp.stack([a, b]), obs1, obs2)
    vout = jax.jit(jax.vmap(f, in_axes=(0, 0, None, None)))(
        jnp.stack([jax.random.key(0), jax.random.key(1)]), batch, active, cfg
    )
    chex.assert_trees_all_close(jax.tree.map(lambda x: x[0], vout), out1)
    chex.assert_trees_all_close(jax.tree.map(lambda x: x[1], vout), out2)
    chex.clear_trace_counter()
