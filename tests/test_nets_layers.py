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
