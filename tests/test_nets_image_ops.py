"""Resampling primitives: rotation direction, round trips, window sums."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nets import image_ops

RNG = np.random.default_rng(0)


@pytest.fixture(scope="module")
def rot():
    return jax.jit(image_ops.rotate_image, static_argnames=("method",))


@pytest.mark.parametrize("method", ["nearest", "bilinear"])
@pytest.mark.parametrize("k", [1, 2, 3])
def test_rotate_by_multiples_of_90_equals_rot90(rot, method, k):
    img = RNG.integers(0, 255, (20, 20, 3)).astype(np.float32)
    out = np.asarray(rot(jnp.asarray(img), k * np.pi / 2, method=method))
    np.testing.assert_allclose(out, np.rot90(img, k, axes=(0, 1)), atol=1e-3)


def test_rotation_direction_matches_world_yaw(rot):
    # A dot one pixel "ahead" in +row rotated by +90 deg lands one pixel towards +col, as +x -> +y.
    img = np.zeros((21, 21), np.float32)
    img[10 + 5, 10] = 1.0  # centre (10, 10), offset (+5, 0)
    out = np.asarray(rot(jnp.asarray(img), np.pi / 2, method="nearest"))
    assert out[10, 10 + 5] == 1.0 and out.sum() == 1.0
    pts = image_ops.rotate_points(jnp.array([5.0, 0.0]), np.pi / 2)
    np.testing.assert_allclose(pts, [0.0, 5.0], atol=1e-6)


def test_nearest_keeps_dtype_and_values(rot):
    seg = RNG.integers(0, 5, (16, 16)).astype(np.int32)
    out = rot(jnp.asarray(seg), 0.4, method="nearest")
    assert out.dtype == jnp.int32
    assert set(np.unique(np.asarray(out))) <= set(np.unique(seg)) | {0}


def test_rotate_then_inverse_is_identity_on_interior(rot):
    n = 64
    rr, cc = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    interior = (rr - 31.5) ** 2 + (cc - 31.5) ** 2 < 20 ** 2
    # Nearest: exact wherever the image is locally constant (away from 8 px block edges).
    blocks = ((rr // 8 + cc // 8) % 3).astype(np.float32)
    edge = (np.abs((rr % 8) - 3.5) > 2.5) | (np.abs((cc % 8) - 3.5) > 2.5)
    for a in (np.pi / 8, 3 * np.pi / 8, 1.0):
        back = np.asarray(rot(rot(jnp.asarray(blocks), a, method="nearest"), -a, method="nearest"))
        assert np.array_equal(back[interior & ~edge], blocks[interior & ~edge])
        assert (back[interior] == blocks[interior]).mean() > 0.9
    # Bilinear on a smooth image: identity up to interpolation smoothing.
    smooth = np.sin(rr / 7.0) * np.cos(cc / 9.0)
    back = np.asarray(rot(rot(jnp.asarray(smooth, jnp.float32), 0.7, method="bilinear"), -0.7,
                          method="bilinear"))
    assert np.abs(back - smooth)[interior].max() < 0.02


def test_unrotate_crop_matches_rotate_and_crop():
    img = jnp.asarray(RNG.normal(size=(48, 48)), jnp.float32)
    a = 0.3
    full = image_ops.rotate_image(img, -a, "bilinear")[8:40, 8:40]
    crop = image_ops.unrotate_crop(img, a, 8, (32, 32), "bilinear")
    np.testing.assert_allclose(full, crop, atol=1e-5)
    # and unrotate_points is where a pixel of the unpadded image goes after pad + rotate
    x = jnp.zeros((32, 32)).at[5, 20].set(1.0)
    xr = image_ops.rotate_image(image_ops.pad_image(x, 8), a, "nearest")
    p = image_ops.unrotate_points(jnp.array([5.0, 20.0]), a, 8, (48, 48))
    assert float(image_ops.sample(xr, p, "nearest")) == 1.0


def test_sample_out_of_bounds_fill():
    img = jnp.arange(9, dtype=jnp.int32).reshape(3, 3)
    pts = jnp.array([[1.0, 1.0], [-1.0, 0.0], [0.0, 2.6], [2.4, 2.4]])
    np.testing.assert_array_equal(image_ops.sample(img, pts, "nearest", fill=-7), [4, -7, -7, 8])
    np.testing.assert_allclose(image_ops.sample(img.astype(jnp.float32), jnp.array([[0.5, 0.5]]),
                                                "bilinear"), [2.0])


def test_window_and_box_sums_match_bruteforce_and_cv2():
    x = (RNG.random((30, 40)) > 0.6).astype(np.int32)
    got = np.asarray(image_ops.window_sum(jnp.asarray(x), (-2, 3), (-5, -1)))
    want = np.zeros_like(x)
    for r in range(30):
        for c in range(40):
            want[r, c] = x[max(r - 2, 0):max(r + 4, 0), max(c - 5, 0):max(c, 0)].sum()
    np.testing.assert_array_equal(got, want)
    for k in ((13, 40), (11, 63), (3, 3)):
        ref = cv2.filter2D(x.astype(np.float32), -1, np.ones(k, np.float32),
                           borderType=cv2.BORDER_CONSTANT)
        np.testing.assert_array_equal(np.asarray(image_ops.box_sum(jnp.asarray(x), k)), ref)


def test_window_sums_read_one_table_for_windows_of_any_offsets():
    """Several windows (one wholly right of the pixel, one wholly below-left) from one table, over a
    leading channel axis, equal each window alone."""
    x = (RNG.random((2, 30, 40)) > 0.5).astype(np.int32)
    windows = (((-6, 6), (-20, 19)), ((-5, 5), (21, 31)), ((2, 4), (-31, -21)))
    got = image_ops.window_sums(jnp.asarray(x), windows)
    for g, (rows, cols) in zip(got, windows):
        want = np.stack([np.asarray(image_ops.window_sum(jnp.asarray(c), rows, cols)) for c in x])
        np.testing.assert_array_equal(np.asarray(g), want)
    with pytest.raises(ValueError, match="empty window"):
        image_ops.window_sums(jnp.asarray(x), (((1, 0), (0, 0)),))


def test_mask_centroids():
    m = np.zeros((2, 10, 10), bool)
    m[0, 2:5, 3:8] = True
    c, n = image_ops.mask_centroids(jnp.asarray(m))
    np.testing.assert_allclose(c, [[3.0, 5.0], [0.0, 0.0]])
    np.testing.assert_array_equal(n, [15, 0])


def test_mask_box_corners():
    m = np.zeros((10, 12), bool)
    m[3, 4] = m[7, 2] = m[5, 9] = True
    np.testing.assert_array_equal(np.asarray(image_ops.mask_box_corners(jnp.asarray(m))), [[3, 2], [7, 9]])
    np.testing.assert_array_equal(np.asarray(image_ops.mask_box_corners(jnp.zeros((10, 12), bool))),
                                  [[0, 0], [9, 11]])


def test_band_sum_is_window_sum_exactly():
    """band_sum (two bfloat16 matrix products) gives window_sum's integers on 0/1 masks, for one
    column range and for two added, windows reaching past the edges included."""
    rng = np.random.default_rng(5)
    x = jnp.asarray(rng.random((3, 57, 70)) < 0.6, jnp.int32)
    for rows, cols in [((-6, 6), ((-20, 19),)), ((-5, 5), ((-31, -21), (21, 31))), ((0, 0), ((0, 0),)),
                       ((3, 40), ((-69, 69),))]:
        got = np.asarray(image_ops.band_sum(x, rows, cols))
        want = sum(np.asarray(image_ops.window_sum(x, rows, c)) for c in cols)
        assert got.dtype == np.int32
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(np.asarray(image_ops.band_sum(x, (-1, 1), (-2, 2))),
                                  np.asarray(image_ops.window_sum(x, (-1, 1), (-2, 2))))
    with pytest.raises(ValueError, match="empty"):
        image_ops.band_sum(x, (1, 0), (0, 0))
    with pytest.raises(ValueError, match="256"):
        image_ops.band_sum(x, (0, 0), (-200, 200))
