"""DIPN: shapes, masking, slot-permutation equivariance, gradients, world deltas, loss."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_clutter import geometry
from mjx_clutter.types import Obs, PushAction
from nets import dipn
from nets.layers import count_params
from nets.push_frame import make_push_frame
from nets.testing import Shape, draw

CFG = dipn.DIPNConfig.small()
N = 64   # obs side
O = 4    # slots

SHAPES = [Shape(20, 20, 0.3, (5, 3)), Shape(34, 28, -0.5, (4, 4), 0.03, "disc"),
          Shape(30, 44, 1.0, (6, 3), 0.04)]
ACTIVE = jnp.array([True, True, True, False])
PUSH = PushAction.make(geometry.pixel_to_world(jnp.array([10.0, 20.0])), 0.2, 0.074)


def _obs(shapes=SHAPES):
    return jax.tree.map(jnp.asarray, draw(shapes, N))


@pytest.fixture(scope="module")
def params():
    # an RBG key: same init code, ~4x faster to compile on CPU than threefry
    return dipn.init_dipn(jax.random.key(1, impl="rbg"), CFG)


@pytest.fixture(scope="module")
def loss_and_grad():
    return jax.jit(jax.value_and_grad(
        lambda p, obs, act, push, tgt: dipn.dipn_loss(p, obs, act, push, tgt, config=CFG)))


@pytest.fixture(scope="module")
def net():
    return jax.jit(lambda p, i: dipn.apply_dipn(p, i, config=CFG))


@pytest.fixture(scope="module")
def inputs_fn():
    return jax.jit(lambda o, a, p: dipn.dipn_inputs(o, a, p, config=CFG))


@pytest.fixture(scope="module")
def world_fn():
    return jax.jit(functools.partial(dipn.predict_world_deltas, config=CFG))


def test_config_sizes():
    n = count_params(dipn.abstract_dipn_params(dipn.DIPNConfig()))
    assert 10_000_000 < n < 11_000_000  # two ResNet-10s + 256-wide f_D / f_I + VFT decoder
    shapes = jax.tree.map(lambda x: x.shape, dipn.abstract_dipn_params(dipn.DIPNConfig()))
    assert shapes["interact"]["fc0"]["kernel"] == (176, 256)
    assert shapes["direct"]["fc0"]["kernel"] == (96, 256)
    assert shapes["decoder"]["fc0"]["kernel"] == (768, 256)
    assert [shapes["decoder"][f"fc{i}"]["kernel"][1] for i in range(5)] == [256, 64, 16, 3, 3]
    assert shapes["scene_encoder"]["fc"]["kernel"] == (512, 512)
    assert shapes["object_encoder"]["fc"]["kernel"] == (512, 64)


def test_inputs_from_images(inputs_fn):
    inp = inputs_fn(_obs(), ACTIVE, PUSH)
    assert inp.scene.shape == (64, 64, 2) and inp.crops.shape == (O, 24, 24)
    np.testing.assert_array_equal(inp.active, [True, True, True, False])
    # the push band: 7 px wide, rows [12, 12 + 37), normalised
    band = np.asarray(inp.scene[..., 1]) * CFG.scene_std[1] + CFG.scene_mean[1]
    assert band.sum() == pytest.approx(7 * 37, abs=0.5)
    assert band[12, 32] == pytest.approx(1.0) and band[11, 32] == pytest.approx(0.0)
    assert band[48, 32] == pytest.approx(1.0) and band[49, 32] == pytest.approx(0.0)
    # each crop is centred on its own object: its centre pixel is on the mask
    crops = np.asarray(inp.crops) * CFG.obj_std + CFG.obj_mean
    assert (crops[:3, 12, 12] > 0.5).all() and (np.abs(crops[3]) < 1e-6).all()
    # centroids agree with the analytic shape centres mapped into the frame
    frame = make_push_frame(PUSH, CFG.start_px)
    want = frame.to_frame(jnp.array([[s.row, s.col] for s in SHAPES]))
    np.testing.assert_allclose(inp.poses[:3], want, atol=0.6)
    # an active slot with no pixels is treated as absent
    inp2 = inputs_fn(_obs(), jnp.array([True, True, True, True]), PUSH)
    assert not bool(inp2.active[3])


def test_shapes_and_world_deltas(params, world_fn):
    d = world_fn(params, _obs(), ACTIVE, PUSH)
    assert d.shape == (O, 3) and np.isfinite(np.asarray(d)).all()
    assert (np.asarray(d[3]) == 0).all()
    # vmap over K pushes (shape only: no extra compile)
    pushes = jax.vmap(lambda a: PushAction.make(PUSH.start_xy_m, a, 0.074))(jnp.linspace(0, 3, 5))
    out = jax.eval_shape(jax.vmap(lambda p: dipn.predict_world_deltas(params, _obs(), ACTIVE, p,
                                                                     config=CFG)), pushes)
    assert out.shape == (5, O, 3)


def test_world_deltas_are_the_frame_prediction_rotated(params, world_fn, inputs_fn, net):
    inp = inputs_fn(_obs(), ACTIVE, PUSH)
    pf = np.asarray(net(params, inp))
    d = np.asarray(world_fn(params, _obs(), ACTIVE, PUSH))
    a = float(PUSH.angle_rad)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    np.testing.assert_allclose(d[:, :2], (pf[:, :2] @ rot.T) * geometry.PIXEL_SIZE_M, atol=1e-7)
    np.testing.assert_allclose(d[:, 2], np.deg2rad(pf[:, 2]), atol=1e-6)


def test_rotating_scene_and_push_together_changes_nothing_in_the_frame(params, inputs_fn, net):
    # Obs and push both turned by +90 deg (np.rot90 == yaw +pi/2): the push frame sees the same
    # scene, so the frame predictions agree and the world deltas turn by +90 deg.
    obs = _obs()
    rot = Obs(colour=jnp.rot90(obs.colour, 1, (0, 1)), depth=jnp.rot90(obs.depth, 1, (0, 1)),
              seg=jnp.rot90(obs.seg, 1, (0, 1)))
    c = (N - 1) / 2
    s = np.asarray(geometry.world_to_pixel(PUSH.start_xy_m))
    s2 = np.array([c - (s[1] - c), c + (s[0] - c)], np.float32)
    push2 = PushAction.make(geometry.pixel_to_world(jnp.asarray(s2)), PUSH.angle_rad + np.pi / 2, 0.074)
    a, b = inputs_fn(obs, ACTIVE, PUSH), inputs_fn(rot, ACTIVE, push2)
    assert (np.abs(np.asarray(a.scene) - np.asarray(b.scene)) < 1e-5).mean() > 0.99
    assert (np.abs(np.asarray(a.crops) - np.asarray(b.crops)) < 1e-5).mean() > 0.99
    np.testing.assert_allclose(a.poses, b.poses, atol=1e-3)
    pa, pb = np.asarray(net(params, a)), np.asarray(net(params, b))
    np.testing.assert_allclose(pa, pb, atol=1e-4 * np.abs(pa).max())
    wa = np.asarray(dipn.frame_to_world_deltas(a.frame, jnp.asarray(pa)))
    wb = np.asarray(dipn.frame_to_world_deltas(b.frame, jnp.asarray(pb)))
    np.testing.assert_allclose(wb[:, :2], np.stack([-wa[:, 1], wa[:, 0]], -1), atol=1e-6)
    np.testing.assert_allclose(wb[:, 2], wa[:, 2], atol=1e-6)


def _random_inputs(seed, batch=2):
    rng = np.random.default_rng(seed)
    f = lambda *shape: jnp.asarray(rng.normal(size=shape), jnp.float32)
    return dipn.DIPNInputs(
        scene=f(batch, 64, 64, 2),
        crops=f(batch, O, 24, 24),
        poses=30 + 10 * f(batch, O, 2),
        action=jnp.broadcast_to(jnp.array([12.0, 32.0, 49.0, 32.0]), (batch, 4)),
        active=jnp.array([[True, True, False, True], [True, False, False, False]]),
        frame=None,
    )


def test_inactive_slots_have_no_effect(params, net):
    inp = _random_inputs(2)
    out = np.asarray(net(params, inp))
    noise = jnp.asarray(np.random.default_rng(3).normal(size=(2, 24, 24)) * 5, jnp.float32)
    changed = inp.replace(crops=inp.crops.at[:, 2].set(noise),
                          poses=inp.poses.at[:, 2].set(jnp.array([1e3, -1e3])))
    out2 = np.asarray(net(params, changed))
    np.testing.assert_array_equal(out2, out)
    assert (out[:, 2] == 0).all() and (out[1, 1:] == 0).all()
    # ... while changing an active slot does change the others (interaction term is live)
    changed = inp.replace(poses=inp.poses.at[0, 3].add(7.0))
    assert np.abs(np.asarray(net(params, changed))[0, 0] - out[0, 0]).max() > 0


def test_permutation_equivariance(params, net, inputs_fn):
    inp = _random_inputs(4)
    perm = jnp.array([3, 0, 2, 1])
    permuted = inp.replace(crops=inp.crops[:, perm], poses=inp.poses[:, perm], active=inp.active[:, perm])
    out, outp = np.asarray(net(params, inp)), np.asarray(net(params, permuted))
    np.testing.assert_allclose(outp, out[:, perm], rtol=1e-5, atol=1e-6)
    # from images: relabelling the seg ids permutes the predictions
    obs = _obs()
    new_id = np.array([0, 3, 1, 4])  # old slot i (seg i+1) becomes slot new_id[i]
    seg = np.asarray(obs.seg)
    seg2 = np.where(seg > 0, new_id[np.clip(seg - 1, 0, 3)] + 1, 0)
    active2 = np.zeros(O, bool)
    active2[new_id[:3]] = True
    a = np.asarray(net(params, inputs_fn(obs, ACTIVE, PUSH)))
    b = np.asarray(net(params, inputs_fn(obs.replace(seg=jnp.asarray(seg2, jnp.int32)),
                                         jnp.asarray(active2), PUSH)))
    np.testing.assert_allclose(b[new_id[:3]], a[:3], rtol=1e-5, atol=1e-6)


def _batch2(tree):
    return jax.tree.map(lambda x: jnp.stack([x, x]), tree)


def test_gradients_finite_and_nonzero_for_every_leaf(params, loss_and_grad):
    pushes = jax.tree.map(lambda x: jnp.stack([x, x + 0.1 * (x.ndim > 0)]), PUSH)
    target = jnp.full((2, O, 3), 0.01, jnp.float32)  # not weak-typed: same trace as below
    loss, g = loss_and_grad(params, _batch2(_obs()), _batch2(ACTIVE), pushes, target)
    assert np.isfinite(float(loss)) and float(loss) > 0
    for path, leaf in jax.tree_util.tree_flatten_with_path(g)[0]:
        a = np.asarray(leaf)
        assert np.isfinite(a).all(), path
        assert np.abs(a).max() > 0, jax.tree_util.keystr(path)


def test_masked_smooth_l1_hand_computed():
    pred = jnp.array([[[1.0, 0.0, 3.0], [9.0, 9.0, 9.0]]])
    target = jnp.zeros((1, 2, 3))
    active = jnp.array([[True, False]])
    # beta 2: 0.5 * 1 / 2 = 0.25; 0; 3 - 1 = 2 -> mean over 3 = 0.75 (slot 1 ignored)
    np.testing.assert_allclose(dipn.masked_smooth_l1(pred, target, active, beta=2.0), 0.75)
    # beta 1: 0.5, 0, 2.5 -> 1.0
    np.testing.assert_allclose(dipn.masked_smooth_l1(pred, target, active, beta=1.0), 1.0)
    assert float(dipn.masked_smooth_l1(pred, target, jnp.zeros((1, 2), bool))) == 0.0


def test_loss_is_zero_at_its_own_prediction(params, world_fn, loss_and_grad):
    # world -> frame target conversion inverts predict_world_deltas; inactive targets are ignored
    d = world_fn(params, _obs(), ACTIVE, PUSH)
    d = d.at[3].set(jnp.array([1.0, -1.0, 2.0]))
    loss, _ = loss_and_grad(params, _batch2(_obs()), _batch2(ACTIVE), _batch2(PUSH), _batch2(d))
    assert float(loss) < 1e-8


def test_functional_training_vmapped_over_seeds(loss_and_grad):
    # two seeds trained side by side with one vmapped optax step: both losses fall
    import optax

    seeds = [dipn.init_dipn(jax.random.key(s, impl="rbg"), CFG) for s in (10, 11)]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *seeds)
    opt = optax.adam(3e-3)
    target = jnp.broadcast_to(jnp.array([0.01, -0.005, 0.1]), (2, O, 3))
    batch = (_batch2(_obs()), _batch2(ACTIVE), _batch2(PUSH), target)

    @jax.jit
    @jax.vmap
    def step(p, s):
        loss, g = jax.value_and_grad(lambda q: dipn.dipn_loss(q, *batch, config=CFG))(p)
        u, s = opt.update(g, s, p)
        return optax.apply_updates(p, u), s, loss

    state = jax.jit(jax.vmap(opt.init))(stacked)
    losses = []
    for _ in range(25):
        stacked, state, loss = step(stacked, state)
        losses.append(np.asarray(loss))
    assert (losses[-1] < 0.9 * losses[0]).all(), losses
    # the vmapped step computed each seed's own loss
    for i in range(2):
        np.testing.assert_allclose(losses[0][i], loss_and_grad(seeds[i], *batch)[0], rtol=1e-5)


def _mirrored_obs(obs, col: int):
    """The obs mirrored about image column ``col`` (pixels beyond the image read 0)."""
    src = 2 * col - np.arange(N)
    ok = (src >= 0) & (src < N)

    def flip(a):
        a = np.asarray(a)
        out = np.zeros_like(a)
        out[:, ok] = a[:, src[ok]]
        return jnp.asarray(out)

    return Obs(colour=flip(obs.colour), depth=flip(obs.depth), seg=flip(obs.seg))


MIRROR_COL = 30
MIRROR_PUSH = PushAction.make(geometry.pixel_to_world(jnp.array([8.0, MIRROR_COL])), 0.0, 0.074)


def test_mirror_sees_the_mirrored_scene_exactly():
    """A push along +row from column 30: mirror=True gives, bit for bit, the inputs of the scene
    flipped about column 30 (scene image, crops, centroids, visibility)."""
    fn = jax.jit(lambda o, m: dipn.dipn_inputs(o, ACTIVE, MIRROR_PUSH, config=CFG, mirror=m))
    obs = _obs()
    got, ref, plain = fn(obs, True), fn(_mirrored_obs(obs, MIRROR_COL), False), fn(obs, False)
    for f in ("scene", "crops", "poses", "active"):
        np.testing.assert_array_equal(np.asarray(getattr(got, f)), np.asarray(getattr(ref, f)), err_msg=f)
    assert not np.array_equal(np.asarray(got.scene), np.asarray(plain.scene))
    # the mirror of the mirror is the scene itself
    back = fn(_mirrored_obs(obs, MIRROR_COL), True)
    np.testing.assert_array_equal(np.asarray(back.crops), np.asarray(plain.crops))


def test_mirror_frame_deltas_matches_moving_mirrored_shapes():
    """Moving a shape by (d_row, d_col, d_yaw) and mirroring it about a column equals mirroring it
    and moving by (d_row, -d_col, -d_yaw): the targets of a mirrored push."""
    d = jnp.array([[3.0, 2.0, 10.0], [-1.0, -4.0, -5.0]])
    got = dipn.mirror_frame_deltas(d, jnp.array([True, False]))
    np.testing.assert_array_equal(np.asarray(got), [[3.0, -2.0, -10.0], [-1.0, -4.0, -5.0]])

    def mirror(s):
        return Shape(s.row, 2 * MIRROR_COL - s.col, -s.yaw_rad, s.half_rc, s.height_m, s.kind)

    s = SHAPES[2]
    dr, dc, dyaw = 3.0, 2.0, np.deg2rad(10.0)
    a = mirror(s.moved(dr, dc, dyaw))
    b = mirror(s).moved(*np.asarray(got[0, :2]), np.deg2rad(float(got[0, 2])))
    np.testing.assert_allclose([a.row, a.col, a.yaw_rad], [b.row, b.col, b.yaw_rad], atol=1e-9)


def test_mirrored_loss_is_the_loss_of_the_mirrored_push(params):
    from nets import training

    obs = _obs()
    tgt = jnp.array([[0.01, 0.004, 0.2], [0.0, -0.002, -0.1], [0.003, 0.0, 0.05], [0.0, 0.0, 0.0]])
    batch = lambda x: jax.tree.map(lambda a: jnp.asarray(a)[None], x)  # noqa: E731
    loss = jax.jit(lambda o, t, m: training.dipn_weighted_loss(
        params, batch(o), ACTIVE[None], batch(MIRROR_PUSH), t[None], 1.0, 1.0, config=CFG, beta=2.0,
        mirror=m))
    mirrored_tgt = tgt * jnp.array([1.0, -1.0, -1.0])  # push along +x: world y is the frame's lateral axis
    got = loss(obs, tgt, jnp.array([True]))
    ref = loss(_mirrored_obs(obs, MIRROR_COL), mirrored_tgt, jnp.array([False]))
    np.testing.assert_allclose(float(got), float(ref), rtol=1e-6)
    assert abs(float(got) - float(loss(obs, tgt, jnp.array([False])))) > 1e-6


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="push_mask_width_px=8 must be odd"):
        dipn.DIPNConfig(push_mask_width_px=8)
    with pytest.raises(ValueError, match="stage_sizes .* and stage_features"):
        dipn.DIPNConfig(stage_sizes=(1, 1))
    with pytest.raises(ValueError, match="decoder_features must end with 3"):
        dipn.DIPNConfig(decoder_features=(16, 4))
