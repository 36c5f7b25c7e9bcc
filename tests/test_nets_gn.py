"""GN: shapes, rotation equivariance of the 16-rotation wrapper, loss, target post-processing."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_clutter.types import Obs
from nets import gn, image_ops
from nets.layers import count_params
from nets.testing import Shape, draw, random_shapes

CFG = gn.GNConfig.tiny()
N = CFG.image_size


def _obs(shapes, size=N):
    return jax.tree.map(jnp.asarray, draw(shapes, size))


# finger_clear_map compiled once, shared by the tests that call it on the same frames
# (args: depth, num_rotations, padded_size)
finger_clear = jax.jit(gn.finger_clear_map, static_argnums=(1, 2))

SCENE = [Shape(14, 12, 0.3, (6, 4), 0.05), Shape(26, 26, -0.7, (5, 3), 0.03),
         Shape(12, 30, 0.0, (4, 4), 0.04, "disc")]


@pytest.fixture(scope="module")
def params():
    # an RBG key: same init code, ~4x faster to compile on CPU than threefry
    return gn.init_gn(jax.random.key(0, impl="rbg"), CFG)


@pytest.fixture(scope="module")
def qmap():
    return jax.jit(functools.partial(gn.grasp_q_map, config=CFG))


@pytest.fixture(scope="module")
def loss_and_grad():
    def f(p, obs, k, px, y):
        return gn.gn_loss(p, obs, k, px, y, config=CFG)
    return jax.jit(jax.value_and_grad(f))


def test_config_sizes():
    # default fits a <= 16 MiB float32 checkpoint; "paper" is the reference's Bottleneck-2048 net
    n_default = count_params(gn.abstract_gn_params(gn.GNConfig()))
    n_paper = count_params(gn.abstract_gn_params(gn.GNConfig.paper()))
    assert 4 * n_default <= 16 * 2**20
    assert 15_000_000 < n_paper < 17_000_000
    shapes = jax.tree.map(lambda x: x.shape, gn.abstract_gn_params(gn.GNConfig.paper()))
    assert shapes["backbone"]["layer4_1"]["Conv_2"]["kernel"] == (1, 1, 512, 2048)
    assert shapes["grip0"]["kernel"] == (13, 63, 1, 1)
    with pytest.raises(ValueError, match="multiple of 32"):
        gn.GNConfig(padded_size=300)


def test_rotation_angles_bring_jaws_onto_cols():
    # rotation k: jaws close along k*pi/8 (from +x/+row towards +y/+col); in the frame -> +col
    ang = gn.rotation_angles(16)
    np.testing.assert_allclose(np.asarray(gn.grasp_angles(16))[[0, 4, 8]], [0.0, np.pi / 2, np.pi], atol=1e-6)
    for k in (0, 3, 8, 13):
        theta = k * np.pi / 8
        jaw = image_ops.rotate_points(jnp.array([np.cos(theta), np.sin(theta)]), ang[k])
        np.testing.assert_allclose(jaw, [0.0, 1.0], atol=1e-6)


def test_shapes_and_finite(params, qmap):
    q = qmap(params, _obs(SCENE))
    assert q.shape == (16, N, N) and q.dtype == jnp.float32
    assert np.isfinite(np.asarray(q)).all()
    # vmaps over a batch of observations (shape-checked without compiling)
    obs2 = jax.tree.map(lambda a: jnp.stack([a, a]), _obs(SCENE))
    qb = jax.eval_shape(jax.vmap(lambda o: gn.grasp_q_map(params, o, config=CFG)), obs2)
    assert qb.shape == (2, 16, N, N)


def test_rotating_the_scene_by_90deg_shifts_rotation_index_by_4(params, qmap):
    # Equivariance of the rotate -> FCN -> unrotate wrapper: q(rot90 obs)[k + 4] = rot90(q(obs)[k]).
    obs = _obs(SCENE)
    obs_r = Obs(colour=jnp.rot90(obs.colour, 1, (0, 1)), depth=jnp.rot90(obs.depth, 1, (0, 1)),
                seg=jnp.rot90(obs.seg, 1, (0, 1)))
    q, qr = np.asarray(qmap(params, obs)), np.asarray(qmap(params, obs_r))
    scale = np.abs(q).max()
    for k in range(16):
        diff = np.abs(qr[(k + 4) % 16] - np.rot90(q[k], 1)) / scale
        assert (diff < 1e-4).mean() > 0.995, k


def test_inputs_unrotate_to_the_padded_obs_on_the_interior(params):
    obs = _obs(SCENE)
    x = gn.rotated_inputs(obs, jnp.arange(16), CFG)  # [16, P, P, 4] normalised
    ref = gn._normalise(gn._raw_padded(obs, CFG), CFG)[CFG.pad:CFG.pad + N, CFG.pad:CFG.pad + N]
    for k in range(16):
        back = image_ops.unrotate_crop(x[k], gn.rotation_angles(16)[k], CFG.pad, (N, N), "nearest")
        same = np.isclose(np.asarray(back), np.asarray(ref), atol=1e-5).all(-1)
        assert same.mean() > (0.999 if k % 4 == 0 else 0.9), k


def test_gradients_finite_and_nonzero_for_every_leaf(params, loss_and_grad):
    obs = jax.tree.map(lambda a: jnp.stack([a, a]), _obs(SCENE))
    loss, g = loss_and_grad(params, obs, jnp.array([3, 10]), jnp.array([[14, 12], [26, 26]]),
                            jnp.array([1.0, 0.0]))
    assert np.isfinite(float(loss))
    for path, leaf in jax.tree_util.tree_flatten_with_path(g)[0]:
        a = np.asarray(leaf)
        assert np.isfinite(a).all(), path
        assert np.abs(a).max() > 0, jax.tree_util.keystr(path)


def _constant_params(params, value):
    """Every weight 0, the last bias = value: GN outputs ``value`` everywhere."""
    p = jax.tree.map(jnp.zeros_like, params)
    p["grip_fc1"]["bias"] = jnp.full_like(p["grip_fc1"]["bias"], value)
    return p


def test_loss_hand_computed(params, loss_and_grad):
    obs = jax.tree.map(lambda a: jnp.stack([a, a]), _obs(SCENE))
    k, px = jnp.array([3, 12]), jnp.array([[14, 12], [20, 5]])
    # q = 0.5 everywhere: label 1 -> w 2 * (0.125 + 0.125) = 0.5; label 0 -> 0.25; mean 0.375
    loss, _ = loss_and_grad(_constant_params(params, 0.5), obs, k, px, jnp.array([1.0, 0.0]))
    np.testing.assert_allclose(loss, 0.375, rtol=1e-6)
    # q = 3: label 0 -> 2 * (3 - 0.5) = 5 (linear branch of the Huber); label 1 -> 2 * 2 * 1.5 = 6
    loss, _ = loss_and_grad(_constant_params(params, 3.0), obs, k, px, jnp.array([0.0, 1.0]))
    np.testing.assert_allclose(loss, 5.5, rtol=1e-6)
    np.testing.assert_allclose(gn.huber(jnp.array([0.5, -2.0, 1.0])), [0.125, 1.5, 0.5])


def test_loss_reads_the_same_values_as_the_q_map(params, qmap, loss_and_grad):
    # the training path (2 rotations) and the inference path (16 rotations) agree on the pixel
    obs1 = _obs(SCENE)
    k, px, y = 5, (14, 12), 1.0
    q = np.asarray(qmap(params, obs1))
    want = 2.0 * (gn.huber(q[k, px[0], px[1]] - y) + gn.huber(q[k + 8, px[0], px[1]] - y))
    obs = jax.tree.map(lambda a: jnp.stack([a, a]), obs1)
    loss, _ = loss_and_grad(params, obs, jnp.array([k, k]), jnp.array([px, px]), jnp.array([y, y]))
    np.testing.assert_allclose(loss, want, rtol=1e-4)


def test_twin_mean_scores_a_grasp_by_both_of_its_rotations(params, qmap):
    # rotations k and k + 8 are the same grasp: twin_mean puts their mean in both, and the
    # executed-grasp value (held-out metrics) reads the map's value there, with and without
    obs = _obs(SCENE)
    raw = np.asarray(qmap(params, obs))
    cfg = gn.GNConfig.tiny(twin_mean=True)
    twin = np.asarray(jax.jit(functools.partial(gn.grasp_q_map, config=cfg))(params, obs))
    np.testing.assert_allclose(twin, 0.5 * (raw + np.roll(raw, 8, axis=0)), atol=1e-6)
    np.testing.assert_array_equal(twin[:8], twin[8:])
    assert np.abs(raw[:8] - raw[8:]).max() > 1e-4  # an untrained net tells the two apart
    k, px = 5, (14, 12)
    value = jax.jit(gn.executed_grasp_value, static_argnames="config")  # jitted: eager is slower
    for c, m in ((CFG, raw), (cfg, twin)):
        v = value(params, obs, jnp.asarray(k), jnp.asarray(px), config=c)
        np.testing.assert_allclose(float(v), m[k, px[0], px[1]], rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="even num_rotations"):
        gn.GNConfig.tiny(num_rotations=3, twin_mean=True)


def test_bfloat16_option(params):
    cfg = gn.GNConfig.tiny(dtype="bfloat16")
    q = jax.jit(functools.partial(gn.grasp_q_map, config=cfg))(params, _obs(SCENE))
    assert q.dtype == jnp.float32 and np.isfinite(np.asarray(q)).all()


@pytest.mark.parametrize("kernel", [(3, 9), (4, 8), (13, 63)])
def test_toeplitz_gripper_conv_equals_the_direct_conv(kernel):
    from nets.layers import conv, toeplitz_conv1
    k = jax.random.normal(jax.random.key(1), (*kernel, 1, 1))
    x = jax.random.normal(jax.random.key(2), (2, 21, 70, 1))
    want = conv(1, kernel).apply({"params": {"kernel": k}}, x)
    got = toeplitz_conv1(x, k)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-4 * float(jnp.abs(want).max()))


def test_rotations_in_chunks_give_the_same_map(params, qmap):
    obs = _obs(SCENE)
    chunked = jax.jit(functools.partial(gn.grasp_q_map, config=CFG, rotation_batch=3))(params, obs)
    np.testing.assert_allclose(np.asarray(chunked), np.asarray(qmap(params, obs)), atol=1e-5)
    with pytest.raises(ValueError, match="rotation_batch"):
        gn.grasp_q_map(params, obs, config=CFG, rotation_batch=0)


def test_gripper_impls_give_the_same_map(params):
    obs = _obs(SCENE)
    maps = [jax.jit(functools.partial(gn.grasp_q_map, config=gn.GNConfig.tiny(gripper_impl=impl)))(params, obs)
            for impl in ("conv", "matmul")]
    np.testing.assert_allclose(np.asarray(maps[0]), np.asarray(maps[1]), atol=1e-5)
    with pytest.raises(ValueError, match="gripper_impl"):
        gn.GNConfig(gripper_impl="fft")


def test_grasp_q_window_of_the_whole_frame_is_the_map(params, qmap):
    """net_px = padded_size: the window's square is the frame itself, so inside the window the map
    is grasp_q_map's (with or without the frame's GroupNorm statistics) and 0 outside."""
    obs = _obs(SCENE)
    full = np.asarray(qmap(params, obs))
    stats = jax.jit(functools.partial(gn.frame_norm_stats, config=CFG))(params, obs)
    shapes = [a.shape for a in jax.tree.leaves(stats)]  # mean and var [R, 1, G] of the head's 3 GroupNorms
    assert len(shapes) == 6 and all(s[:2] == (16, 1) for s in shapes)
    win = jax.jit(functools.partial(gn.grasp_q_window, config=CFG, window_px=40, net_px=64))
    origin = np.asarray(gn.target_window_origin(obs.seg == 1, 40))
    inside = np.zeros((N, N), bool)
    inside[max(origin[0], 0):origin[0] + 40, max(origin[1], 0):origin[1] + 40] = True
    cells = jax.jit(functools.partial(gn.frame_norm_stats, config=CFG, cells=True))(params, obs)
    assert {a.shape[2:4] for a in jax.tree.leaves(cells) if a.ndim == 5} == {(CFG.padded_size // 32,) * 2}
    for st in (None, stats, cells):
        q = np.asarray(win(params, obs, 0, frame_stats=st))
        np.testing.assert_allclose(q[:, inside], full[:, inside], atol=1e-5)
        assert (q[:, ~inside] == 0).all()
    with pytest.raises(ValueError, match="net_px"):
        gn.grasp_q_window(params, obs, 0, config=CFG, window_px=40, net_px=32)
    with pytest.raises(ValueError, match="align"):
        gn.grasp_q_window(params, obs, 0, config=CFG, window_px=20, net_px=32, align=3)


def test_grasp_q_window_with_the_frames_statistics_is_closer_to_the_map():
    """A square half the frame's side: normalised as the whole frame was (frame_norm_stats), the
    window's map is much closer to grasp_q_map than with the square's own statistics."""
    cfg = gn.GNConfig.tiny(image_size=96, padded_size=160)
    p = gn.init_gn(jax.random.key(3, impl="rbg"), cfg)
    obs = _obs([Shape(40, 44, 0.3, (9, 6), 0.05), Shape(60, 58, -0.7, (8, 5), 0.03),
                Shape(30, 66, 0.0, (6, 6), 0.04, "disc")], 96)
    full = np.asarray(jax.jit(functools.partial(gn.grasp_q_map, config=cfg))(p, obs))
    stats = jax.jit(functools.partial(gn.frame_norm_stats, config=cfg))(p, obs)
    win = jax.jit(functools.partial(gn.grasp_q_window, config=cfg, window_px=24, net_px=96))
    target = np.asarray(obs.seg) == 1
    cells = jax.jit(functools.partial(gn.frame_norm_stats, config=cfg, cells=True))(p, obs)
    err = {k: np.abs(np.asarray(win(p, obs, 0, frame_stats=st))[:, target] - full[:, target]).mean()
           for k, st in (("own", None), ("frame", stats), ("cells", cells))}
    assert err["frame"] < 0.25 * err["own"], err
    assert err["cells"] < 0.25 * err["own"], err  # the square's middle with the frame's other cells
    with pytest.raises(ValueError, match="multiple of 32"):
        gn.grasp_q_window(p, obs, 0, config=cfg, window_px=24, net_px=96, align=16, frame_stats=cells)


# ---------------------------------------------------------------- target post-processing
TN, TP = 96, 160  # image and padded sizes for the post-processing tests (net-independent)


@pytest.fixture(scope="module", params=[None, 64], ids=["frame", "window"])
def target_q(request):
    return jax.jit(functools.partial(gn.target_grasp_q, padded_size=TP, window_px=request.param))


def _seg(shapes):
    return jnp.asarray(draw(shapes, TN).seg)


def test_target_only_inside_its_mask(target_q):
    seg = _seg([Shape(48, 48, 0.0, (5, 5))])
    q = np.asarray(target_q(jnp.ones((16, TN, TN)), seg, 0))
    assert q.shape == (16, TN, TN)
    assert (q[:, np.asarray(seg) != 1] == 0).all()
    assert (q[:, 48, 48] == 1.0).all()  # lone small target: no crowding, finger pads clear
    assert (np.asarray(target_q(jnp.ones((16, TN, TN)), seg, 1)) == 0).all()  # absent target


def test_crowding_halves_or_zeroes_along_the_jaw_axis():
    # k = 0 closes the jaws along +row (x). The 13 x 40 footprint spans row offsets -20..19 (along
    # the jaws) and col offsets -6..6 (across). Collision check off to isolate the crowding rule.
    post = gn.TargetGraspConfig(check_collision=False)
    f = jax.jit(functools.partial(gn.target_grasp_q, padded_size=TP, post=post))
    ones = jnp.ones((16, TN, TN))
    target = Shape(48, 48, 0.0, (4, 4))
    cases = [  # (neighbour, expected q at k=0)
        (Shape(63, 48, 0.0, (3, 8)), 0.0),    # rows 60..66 x 13 cols = 91 > 52
        (Shape(66, 48, 0.0, (1, 8)), 0.5),    # rows 65..67 x 13 = 39 in (26, 52]
        (Shape(66.5, 48, 0.0, (0.5, 8)), 1.0),  # rows 66..67 x 13 = 26, not > 26
        (Shape(69, 48, 0.0, (1, 8)), 1.0),    # rows 68..70: beyond offset 19
    ]
    for neighbour, want in cases:
        q = np.asarray(f(ones, _seg([target, neighbour]), 0))
        assert q[0, 48, 48] == want, neighbour
        assert q[8, 48, 48] == want, neighbour  # k + 8 is the same grasp
        assert q[4, 48, 48] == 1.0, neighbour   # jaws along +col: the neighbour is outside


def test_finger_collision_zeroes(target_q):
    ones = jnp.ones((16, TN, TN))
    target = Shape(48, 48, 0.0, (4, 4))
    # a neighbour under the +row finger pad (row offsets 21..31, cols -5..5), beyond the footprint
    scene = [target, Shape(48 + 24, 48, 0.0, (1, 1))]  # 3 x 3 = 9 > 5 pixels under a pad
    q = np.asarray(target_q(ones, _seg(scene), 0))
    assert q[0, 48, 48] == 0.0 and q[4, 48, 48] == 1.0
    tiny = [target, Shape(48 + 24, 48, 0.0, (0.5, 0.5))]  # 1 pixel: tolerated (<= 5)
    assert np.asarray(target_q(ones, _seg(tiny), 0))[0, 48, 48] == 1.0
    post = gn.TargetGraspConfig(check_collision=False)
    q = np.asarray(gn.target_grasp_q(ones, _seg(scene), 0, padded_size=TP, post=post))
    assert q[0, 48, 48] == 1.0


def test_diagonal_grasp_sees_diagonal_neighbour(target_q):
    # k = 4 is jaws along +col; k = 2 along the diagonal (+row, +col) / sqrt(2).
    ones = jnp.ones((16, TN, TN))
    d = 25 / np.sqrt(2)
    scene = [Shape(48, 48, 0.0, (3, 3)), Shape(48 + d, 48 + d, 0.0, (2, 2))]
    q = np.asarray(target_q(ones, _seg(scene), 0))
    assert q[2, 48, 48] == 0.0      # pad along the diagonal hits the neighbour
    assert q[6, 48, 48] == 1.0      # the other diagonal is clear
    assert q[0, 48, 48] == 1.0 and q[4, 48, 48] == 1.0


def test_target_window_gives_the_whole_frames_map():
    """target_grasp_q(window_px=64) equals the whole-frame rules for every visible object of random
    scenes of both libraries (yaws at random, objects up to the image's edges, neighbours crowding)."""
    from mjx_clutter import render
    from mjx_clutter.world import make_world

    rng = np.random.default_rng(3)
    both = jax.jit(jax.vmap(lambda q, seg, t: (gn.target_grasp_q(q, seg, t),
                                                gn.target_grasp_q(q, seg, t, window_px=64)), in_axes=(None, None, 0)))
    compared = 0
    for pool, scenes in (("mixed", 3), ("dipn", 1)):
        w = make_world(pool)
        o = w.num_slots
        for _ in range(scenes):
            qpos = np.zeros((o, 7), np.float32)
            qpos[:, :2] = np.array([0.5, 0.0]) + rng.uniform(-0.23, 0.23, (o, 2))
            yaw = rng.uniform(0, 2 * np.pi, o)
            qpos[:, 2], qpos[:, 3], qpos[:, 6] = w.half_height_m, np.cos(yaw / 2), np.sin(yaw / 2)
            active = rng.uniform(size=o) < (0.7 if pool == "mixed" else 0.3)
            obs = render.render_qpos(w, qpos, active, np.full((o, 3), 0.5, np.float32))
            q_map = jnp.asarray(rng.uniform(size=(16, 224, 224)), jnp.float32)
            seen = np.unique(np.asarray(obs.seg))
            slots = jnp.asarray(seen[seen > 0] - 1, jnp.int32)
            full, win = both(q_map, obs.seg, slots)
            np.testing.assert_array_equal(np.asarray(win), np.asarray(full))
            compared += len(slots)
            assert (np.asarray(full) > 0).any()
    assert compared >= 20


def test_best_grasp():
    q = jnp.zeros((16, 8, 8)).at[5, 2, 7].set(0.9)
    v, k, r, c = gn.best_grasp(q)
    assert (float(v), int(k), int(r), int(c)) == (pytest.approx(0.9), 5, 2, 7)


def test_a_few_sgd_steps_fit_two_grasps(params):
    import optax

    obs = jax.tree.map(lambda a: jnp.stack([a, a]), _obs(SCENE))
    k, px, y = jnp.array([3, 10]), jnp.array([[14, 12], [26, 26]]), jnp.array([1.0, 0.0])
    opt = optax.adam(1e-3)

    @jax.jit
    def step(p, s):
        loss, g = jax.value_and_grad(lambda q: gn.gn_loss(q, obs, k, px, y, config=CFG))(p)
        u, s = opt.update(g, s, p)
        return optax.apply_updates(p, u), s, loss

    p, s = params, opt.init(params)
    losses = []
    for _ in range(15):
        p, s, loss = step(p, s)
        losses.append(float(loss))
    assert losses[-1] < 0.25 * losses[0], losses


def test_foreground_labels_hand_made():
    """A 21 x 13 px block alone: its interior (4 px in from the edges) is graspable across its 13
    px width; a second block 26 px to the right of the centre puts an object under the right finger."""
    d = np.zeros((96, 96), np.float32)
    d[38:59, 42:55] = 0.03  # rows 38..58, cols 42..54: centre (48, 48)
    lab = np.asarray(gn.foreground_labels(jnp.asarray(d)))
    assert lab[48, 48] == 0.5 and lab[42, 46] == 0.5 and lab[54, 50] == 0.5
    assert lab[48, 45] == 0.0 and lab[41, 48] == 0.0  # the 9 x 9 window leaves the block
    assert lab[10, 10] == 0.0 and set(np.unique(lab)) == {0.0, 0.5}
    assert (lab > 0).sum() == (21 - 8) * (13 - 8)
    d2 = d.copy()
    d2[44:53, 73:78] = 0.02  # under the right finger of the centre pixels (cols 68..80)
    lab2 = np.asarray(gn.foreground_labels(jnp.asarray(d2)))
    assert lab2[48, 48] == 0.0
    # a neighbour lower than the finger tips (5 mm under a 6 cm block's top) is no collision
    d3 = d2.copy()
    d3[38:59, 42:55] = 0.06
    assert np.asarray(gn.foreground_labels(jnp.asarray(d3)))[48, 48] == 0.5


def test_map_loss_adds_to_the_executed_grasp_loss(params, loss_and_grad):
    obs = jax.tree.map(lambda a: jnp.stack([a, a]), _obs(SCENE))
    k, px, y = jnp.array([3, 12]), jnp.array([[14, 12], [20, 5]]), jnp.array([1.0, 0.0])
    f = jax.jit(jax.value_and_grad(lambda p, w: gn.gn_loss(p, obs, k, px, y, config=CFG, map_weight=w)))
    base, _ = f(params, 0.0)
    with_map, grads = f(params, 1.0)
    ref, _ = loss_and_grad(params, obs, k, px, y)
    np.testing.assert_allclose(float(base), float(ref), rtol=1e-6)
    assert float(with_map) > float(base)
    assert all(np.isfinite(np.asarray(g)).all() for g in jax.tree.leaves(grads))


def test_finger_clear_map_sees_what_the_fingers_land_on():
    # 224 px heightmap (2 mm pixels): a 2 cm-high object under the grasp, a 5 cm block whose
    # near edge is 24 px along +row (x) from it: under a finger at k = 0 (jaws along +row, finger
    # cols 21..27 in the frame), not at k = 4 (jaws along +col).
    depth = np.zeros((224, 224), np.float32)
    depth[100:111, 100:111] = 0.02
    depth[100 + 5 + 24:140, 98:113] = 0.05
    clear = np.asarray(finger_clear(jnp.asarray(depth)))
    assert clear.shape == (16, 224, 224)
    assert not clear[0, 105, 105] and not clear[8, 105, 105]  # k + 8 is the same grasp
    assert clear[4, 105, 105] and clear[12, 105, 105]
    depth[129:, :] = 0.0  # block gone: every rotation clear
    assert np.asarray(gn.finger_clear_map(jnp.asarray(depth)))[:, 105, 105].all()
    # a block lower than the finger tips (surface - 4 cm) does not stop them
    high = np.zeros((224, 224), np.float32)
    high[100:111, 100:111] = 0.06
    high[129:140, 98:113] = 0.015
    assert np.asarray(gn.finger_clear_map(jnp.asarray(high)))[0, 105, 105]


def test_one_object_map_sees_two_objects_between_the_jaws():
    # object 1 under the grasp at (105, 105); object 2 starts 12 px along +row (x): between the
    # fingers (inner edges 20 px out) when the jaws close along rows (k = 0, 8), outside the
    # +-5 row band when they close along cols (k = 4, 12)
    seg = np.zeros((224, 224), np.int32)
    seg[100:111, 100:111] = 1
    seg[117:130, 98:113] = 2
    one = np.asarray(jax.jit(gn.one_object_map)(jnp.asarray(seg)))
    assert one.shape == (16, 224, 224)
    assert not one[0, 105, 105] and not one[8, 105, 105]
    assert one[4, 105, 105] and one[12, 105, 105]
    assert one[:, 30, 30].all()  # empty table
    seg[117:130] = 0  # the second object gone: every rotation sweeps over one object
    assert np.asarray(gn.one_object_map(jnp.asarray(seg)))[:, 105, 105].all()

def test_jaws_hold_map_sees_grasps_on_empty_table():
    # a 3 cm block at rows/cols 100..110; jaws closing along rows (k = 0) centred 15 px beyond
    # its edge still sweep over it (inner edges 20 px out), across it (k = 4) they do not
    depth = np.zeros((224, 224), np.float32)
    depth[100:111, 100:111] = 0.03
    hold = np.asarray(jax.jit(gn.jaws_hold_map)(jnp.asarray(depth)))
    assert hold.shape == (16, 224, 224)
    assert hold[:, 105, 105].all()  # on the block: every rotation holds it
    assert not hold[:, 30, 30].any()  # empty table
    assert hold[0, 125, 105] and hold[8, 125, 105] and not hold[4, 125, 105] and not hold[12, 125, 105]
    assert not np.asarray(gn.jaws_hold_map(jnp.asarray(depth * 0.2)))[:, 105, 105].any()  # 6 mm: below min_held_m
    # grasp_check_map = finger_clear_map & jaws_hold_map; min_held_m = 0: the finger rule alone
    both = np.asarray(gn.grasp_check_map(jnp.asarray(depth)))
    np.testing.assert_array_equal(both, np.asarray(gn.finger_clear_map(jnp.asarray(depth))) & hold)
    off = gn.FingerCheck(min_held_m=0.0)
    np.testing.assert_array_equal(np.asarray(gn.grasp_check_map(jnp.asarray(depth), check=off)),
                                  np.asarray(gn.finger_clear_map(jnp.asarray(depth))))


def test_finger_check_rejects_bad_geometry():
    with pytest.raises(ValueError, match="min_held_m=-0.01"):
        gn.FingerCheck(min_held_m=-0.01)
    with pytest.raises(ValueError, match="finger_cols"):
        gn.FingerCheck(finger_cols=(27, 21))
    with pytest.raises(ValueError, match="finger_rows=-1"):
        gn.FingerCheck(finger_rows=-1)


def test_collision_negatives_label_blocked_rotations_after_a_success(params):
    # a low block to grasp at (8, 20); a 5 cm block 26 px along +row: under a finger at k = 0
    # (jaws along rows, finger cols 21..27 in the frame), not at k = 4 (jaws along cols)
    obs = _obs([Shape(8, 20, 0.0, (3, 3), 0.02), Shape(34, 20, 0.0, (3, 5), 0.05)])
    px = jnp.array([8, 20])
    f = jax.jit(functools.partial(gn.collision_negatives_loss, config=CFG))
    clear = np.asarray(finger_clear(obs.depth, 16, CFG.padded_size))[:, 8, 20]
    assert not clear[0] and not clear[8] and clear[4] and clear[12]
    q = np.asarray(jax.jit(gn._outputs_at, static_argnums=4)(params, obs, jnp.arange(16), px, CFG)[2])
    blocked = ~clear
    blocked[[4, 12]] = False  # the executed grasp and its twin are never their own negatives
    want = np.mean(np.asarray(gn.huber(jnp.asarray(q[blocked]))))
    np.testing.assert_allclose(float(f(params, obs, 4, px, 1.0)), want, rtol=1e-5)
    assert float(f(params, obs, 4, px, 0.0)) == 0.0  # after a failure: no negatives
    lone = _obs([Shape(8, 20, 0.0, (3, 3), 0.02)])
    assert float(f(params, lone, 4, px, 1.0)) == 0.0  # nothing to land on
    # in gn_loss: weight x the term, added per grasp
    b = jax.tree.map(lambda x: x[None], obs)
    args = (params, b, jnp.array([4]), px[None], jnp.array([1.0]))
    loss = jax.jit(functools.partial(gn.gn_loss, config=CFG), static_argnames="collision_weight")
    np.testing.assert_allclose(float(loss(*args, collision_weight=0.5)), float(loss(*args)) + 0.5 * want, rtol=1e-4)


def test_finger_check_at_a_pixel_matches_the_map():
    # the training loss reads the check in the net's own rotated inputs; it must agree with
    # finger_clear_map (what the planners apply) at every rotation of every pixel
    rng = np.random.default_rng(3)
    obs = _obs(random_shapes(rng, 6, N))
    full = np.asarray(finger_clear(obs.depth, 16, CFG.padded_size))
    ks = jnp.arange(16)
    x = gn.rotated_inputs(obs, ks, CFG)
    at = jax.jit(lambda px: gn._clear_at(x, ks, px, CFG, gn.FingerCheck()))
    pixels = rng.integers(0, N, (40, 2))
    got = np.stack([np.asarray(at(jnp.asarray(p))) for p in pixels])
    np.testing.assert_array_equal(got, full[:, pixels[:, 0], pixels[:, 1]].T)
    assert 0 < got.mean() < 1  # both outcomes occur
