"""nets.layers: the flat-drawn initializers give jax's numbers exactly."""

import jax
import numpy as np
import pytest

from nets import layers

SHAPES = [(12, 5), (2, 3, 4), (1, 2, 3, 4)]
CONV = (3, 5, 4, 8)  # a rank-4 reference draw costs seconds to compile: only for the inits in use


@pytest.mark.parametrize("distribution", ["normal", "truncated_normal", "uniform"])
@pytest.mark.parametrize("mode", ["fan_in", "fan_out", "fan_avg"])
def test_variance_scaling_equals_jax(mode, distribution):
    ours = layers.variance_scaling(1.7, mode, distribution)
    ref = jax.nn.initializers.variance_scaling(1.7, mode, distribution)
    for i, shape in enumerate(SHAPES):
        key = jax.random.key(i)
        a, b = ours(key, shape), ref(key, shape)
        assert a.shape == shape and a.dtype == b.dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=str(shape))


def test_named_inits_equal_flax_defaults():
    key = jax.random.key(5)
    for shape in (CONV, *SHAPES):
        np.testing.assert_array_equal(layers.lecun_normal(key, shape), jax.nn.initializers.lecun_normal()(key, shape))
        np.testing.assert_array_equal(layers.conv_init(key, shape),
                                      jax.nn.initializers.variance_scaling(2.0, "fan_out", "normal")(key, shape))


def test_bad_arguments_are_clear_errors():
    with pytest.raises(ValueError, match="rank >= 2"):
        layers.lecun_normal(jax.random.key(0), (4,))
    with pytest.raises(ValueError, match="unknown mode 'fan_out2'"):
        layers.variance_scaling(1.0, "fan_out2", "normal")
    with pytest.raises(ValueError, match="unknown distribution 'gauss'"):
        layers.variance_scaling(1.0, "fan_in", "gauss")


def test_space_to_depth_stem_is_the_stem_conv():
    """The 7x7/2 stem as a 4x4 conv of the space-to-depth input: same params, same output, also
    inside GN and DIPN (weights of either stem_impl load into the other)."""
    import dataclasses

    import jax.numpy as jnp

    from nets.dipn import DIPNConfig, PushPredictionNet
    from nets.gn import GNConfig, GraspNet

    x = jax.random.normal(jax.random.key(0), (2, 3, 18, 22, 4))  # two leading dims, H != W
    stem = layers.conv(5, 7, 2)
    p = stem.init(jax.random.key(1), x)["params"]
    np.testing.assert_allclose(layers.space_to_depth_conv7s2(x, p["kernel"]), stem.apply({"params": p}, x),
                               rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="even H and W"):
        layers.space_to_depth_conv7s2(x[..., 1:, :, :], p["kernel"])

    gn = GNConfig.tiny()
    gx = jax.random.normal(jax.random.key(2), (3, gn.padded_size, gn.padded_size, 4))
    gp = jax.jit(GraspNet(gn).init)(jax.random.key(3), gx)["params"]  # jitted: eager op-by-op is slower here
    s2d = dataclasses.replace(gn, stem_impl="space_to_depth")
    assert jax.tree.structure(jax.eval_shape(GraspNet(s2d).init, jax.random.key(3), gx)["params"]) == \
        jax.tree.structure(gp)
    np.testing.assert_allclose(jax.jit(GraspNet(s2d).apply)({"params": gp}, gx),
                               jax.jit(GraspNet(gn).apply)({"params": gp}, gx), rtol=1e-4, atol=1e-5)

    dc = DIPNConfig(image_size=32, crop_size=16, stage_features=(8, 8, 8, 8), stem_features=8, scene_features=16,
                    obj_features=8)
    o = 3
    normal = lambda i, shape: jax.random.normal(jax.random.key(i), shape)
    inputs = (normal(4, (2, 32, 32, 2)), normal(5, (2, o, 16, 16)), normal(6, (2, o, 2)), normal(7, (2, 4)),
              jnp.ones((2, o), bool))
    dp = jax.jit(PushPredictionNet(dc).init)(jax.random.key(8), *inputs)["params"]
    ds2d = dataclasses.replace(dc, stem_impl="space_to_depth")
    np.testing.assert_allclose(jax.jit(PushPredictionNet(ds2d).apply)({"params": dp}, *inputs),
                               jax.jit(PushPredictionNet(dc).apply)({"params": dp}, *inputs), rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="stem_impl"):
        GNConfig(stem_impl="fft")


def test_group_norm_is_flax_group_norm_and_records_or_reads_its_statistics():
    import flax.linen as nn
    import jax.numpy as jnp

    x = jax.random.normal(jax.random.key(0), (3, 9, 11, 16)) * 2.0 + 0.5
    flax_gn = nn.GroupNorm(num_groups=8)
    variables = flax_gn.init(jax.random.key(1), x)
    variables = jax.tree.map(lambda a: a + 0.3 * jax.random.normal(jax.random.key(2), a.shape), variables)
    ours = layers.GroupNorm(8)
    np.testing.assert_allclose(np.asarray(ours.apply(variables, x)), np.asarray(flax_gn.apply(variables, x)),
                               atol=1e-6)  # the same parameters, the same numbers
    y, stats = ours.apply(variables, x, mutable=[layers.NORM_STATS])
    assert stats[layers.NORM_STATS]["mean"].shape == (3, 8)
    # a corner of x normalised with the whole input's statistics is the corner of the whole output
    corner = ours.apply({**variables, **stats}, x[:, :4, :5])
    np.testing.assert_allclose(np.asarray(corner), np.asarray(y[:, :4, :5]), atol=1e-6)
    own = ours.apply(variables, x[:, :4, :5])
    assert float(jnp.abs(own - y[:, :4, :5]).max()) > 1e-2  # with its own statistics it differs
    with pytest.raises(ValueError, match="groups"):
        layers.GroupNorm(5).init(jax.random.key(0), x)


def test_group_norm_cell_sums_and_statistics_of_own_cells_with_given_sums():
    """cell_px: the recorded cell sums add up to the input's statistics; normalising part of the
    input with its own cells and the rest's sums given is normalising the whole input."""
    import jax.numpy as jnp

    x = jax.random.normal(jax.random.key(0), (2, 8, 12, 16)) * 1.5 - 0.2
    norm = layers.GroupNorm(8, cell_px=4)
    variables = norm.init(jax.random.key(1), x)
    variables = jax.tree.map(lambda a: a + 0.3 * jax.random.normal(jax.random.key(2), a.shape), variables)
    y, rec = norm.apply(variables, x, mutable=[layers.NORM_STATS])
    st = rec[layers.NORM_STATS]
    assert st["cell_sum"].shape == (2, 2, 3, 8) and float(st["cell_n"][0]) == 4 * 4 * 2
    n = 8 * 12 * 2
    np.testing.assert_allclose(np.asarray(st["cell_sum"].sum((1, 2)) / n), np.asarray(st["mean"]), atol=1e-5)
    # the right 8 columns (cells 1-2 of each row) as the input, the left 4 columns given as sums;
    # of the input only its cells in row 1 count as its own, row 0's cells given too
    own = jnp.zeros((2, 2, 2), bool).at[:, 1].set(True)
    given = jnp.ones((2, 2, 3), bool).at[:, 1, 1:].set(False)[..., None]
    out = {"own_cells": own, "out_n": st["cell_n"] * 4,
           "out_sum": (st["cell_sum"] * given).sum((1, 2)), "out_sum2": (st["cell_sum2"] * given).sum((1, 2))}
    part = norm.apply({**variables, layers.NORM_STATS: out}, x[:, :, 4:])
    np.testing.assert_allclose(np.asarray(part), np.asarray(y[:, :, 4:]), atol=1e-5)
    with pytest.raises(ValueError, match="cell_px"):
        layers.GroupNorm(8, cell_px=5).apply(variables, x, mutable=[layers.NORM_STATS])
