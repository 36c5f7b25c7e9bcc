"""Jittable image resampling shared by GN, DIPN and the imagination step.

Pixel convention (``mjx_clutter.geometry``): ``image[row, col]``, coordinates are ``(row, col)``
floats, integer values at pixel centres. An angle rotates ``(row, col)`` vectors from +row towards
+col, i.e. exactly as a world yaw rotates ``(x, y)``::

    R(a) = [[cos a, -sin a],
            [sin a,  cos a]]          (acting on column vectors (row, col))

``rotate_image(img, a)`` rotates the *content* by ``+a`` about the image centre. Rotating by
+pi/2 equals ``np.rot90(img, k=1)``.

Every resampler here uses inverse mapping: for each destination pixel it computes the source
coordinate and reads it, so there are no holes.
"""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp

Method = Literal["nearest", "bilinear"]


def rotation_matrix(angle_rad: jax.Array) -> jax.Array:
    """[..., ] angle -> [..., 2, 2] matrix rotating (row, col) vectors from +row towards +col."""
    c, s = jnp.cos(angle_rad), jnp.sin(angle_rad)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def rotate_points(points_rc: jax.Array, angle_rad: jax.Array) -> jax.Array:
    """[..., 2] (row, col) vectors rotated by ``angle_rad`` (same sense as ``rotation_matrix``)."""
    c, s = jnp.cos(angle_rad), jnp.sin(angle_rad)
    r, q = points_rc[..., 0], points_rc[..., 1]
    return jnp.stack([c * r - s * q, s * r + c * q], -1)


def pixel_grid(height: int, width: int, dtype=jnp.float32) -> jax.Array:
    """[height, width, 2] (row, col) of every pixel centre."""
    rr, cc = jnp.meshgrid(
        jnp.arange(height, dtype=dtype), jnp.arange(width, dtype=dtype), indexing="ij"
    )
    return jnp.stack([rr, cc], -1)


def image_centre(height: int, width: int) -> tuple[float, float]:
    """Rotation centre of a ``height x width`` image: the middle of its pixel centres."""
    return ((height - 1) / 2.0, (width - 1) / 2.0)


def bcast_last(v: jax.Array, like: jax.Array) -> jax.Array:
    """Reshape a [..., 2]-style vector ``v`` [n] to broadcast against ``like`` [..., n] (same rank)."""
    v = jnp.asarray(v)
    return v.reshape((1,) * (like.ndim - v.ndim) + v.shape)


def sample(img: jax.Array, coords_rc: jax.Array, method: Method = "nearest", fill=0) -> jax.Array:
    """Read ``img`` [H, W, *C] at float (row, col) ``coords_rc`` [*S, 2] -> [*S, *C].

    nearest: the pixel whose centre is closest (dtype kept; out-of-bounds -> ``fill``).
    bilinear: interpolation between the 4 surrounding centres, zero-weighted outside the image
    (so the border fades towards ``fill`` = 0); returns a floating dtype.
    """
    height, width = img.shape[:2]
    extra = (1,) * (img.ndim - 2)
    r, c = coords_rc[..., 0], coords_rc[..., 1]
    if method == "nearest":
        ri, ci = jnp.round(r), jnp.round(c)
        ok = (ri >= 0) & (ri <= height - 1) & (ci >= 0) & (ci <= width - 1)
        ri = jnp.clip(ri, 0, height - 1).astype(jnp.int32)
        ci = jnp.clip(ci, 0, width - 1).astype(jnp.int32)
        vals = img[ri, ci]
        return jnp.where(ok.reshape(ok.shape + extra), vals, jnp.asarray(fill, img.dtype))
    if method == "bilinear":
        if fill != 0:
            raise ValueError("bilinear sampling supports fill=0 only")
        fimg = img if jnp.issubdtype(img.dtype, jnp.floating) else img.astype(jnp.float32)
        r0, c0 = jnp.floor(r), jnp.floor(c)
        fr, fc = r - r0, c - c0
        out = jnp.zeros(coords_rc.shape[:-1] + img.shape[2:], fimg.dtype)
        for dr, dc, w in ((0, 0, (1 - fr) * (1 - fc)), (0, 1, (1 - fr) * fc),
                          (1, 0, fr * (1 - fc)), (1, 1, fr * fc)):
            rr, cc = r0 + dr, c0 + dc
            ok = (rr >= 0) & (rr <= height - 1) & (cc >= 0) & (cc <= width - 1)
            vals = fimg[jnp.clip(rr, 0, height - 1).astype(jnp.int32),
                        jnp.clip(cc, 0, width - 1).astype(jnp.int32)]
            wt = jnp.where(ok, w, 0.0).astype(fimg.dtype)
            out = out + wt.reshape(wt.shape + extra) * vals
        return out
    raise ValueError(f"unknown resampling method {method!r}: expected 'nearest' or 'bilinear'")


def rotate_image(img: jax.Array, angle_rad, method: Method = "nearest", fill=0) -> jax.Array:
    """Rotate the content of ``img`` [H, W, *C] by ``angle_rad`` about the image centre.

    out[p] = img[c + R(-angle) (p - c)]. ``angle_rad`` may be traced. +pi/2 == ``np.rot90(k=1)``.
    """
    height, width = img.shape[:2]
    grid = pixel_grid(height, width)
    centre = bcast_last(jnp.asarray(image_centre(height, width), jnp.float32), grid)
    src = rotate_points(grid - centre, -jnp.asarray(angle_rad, jnp.float32))
    return sample(img, src + centre, method, fill)


def pad_image(img: jax.Array, pad: int, value=0) -> jax.Array:
    """Pad the two leading (row, col) axes of ``img`` by ``pad`` pixels on every side."""
    widths = ((pad, pad), (pad, pad)) + ((0, 0),) * (img.ndim - 2)
    return jnp.pad(img, widths, constant_values=value)


def unrotate_crop(img_rot: jax.Array, angle_rad, pad: int, out_hw: tuple[int, int],
                  method: Method = "bilinear") -> jax.Array:
    """Undo ``rotate_image(pad_image(x, pad), angle_rad)`` and crop the ``out_hw`` interior.

    Equals ``rotate_image(img_rot, -angle_rad)[pad:pad+h, pad:pad+w]`` but samples only the
    cropped pixels. img_rot: [P, P, *C] -> [h, w, *C].
    """
    height, width = img_rot.shape[:2]
    grid = pixel_grid(*out_hw)
    centre = bcast_last(jnp.asarray(image_centre(height, width), jnp.float32), grid)
    src = rotate_points(grid + pad - centre, jnp.asarray(angle_rad, jnp.float32)) + centre
    return sample(img_rot, src, method)


def unrotate_points(points_rc: jax.Array, angle_rad, pad: int, padded_hw: tuple[int, int]) -> jax.Array:
    """Where an (unpadded) image pixel ``points_rc`` [..., 2] lands after pad + rotate_image."""
    points_rc = jnp.asarray(points_rc, jnp.float32)
    centre = bcast_last(jnp.asarray(image_centre(*padded_hw), jnp.float32), points_rc)
    return rotate_points(points_rc + pad - centre, jnp.asarray(angle_rad, jnp.float32)) + centre


def window_sum(x: jax.Array, row_offsets: tuple[int, int], col_offsets: tuple[int, int]) -> jax.Array:
    """Exact sums of ``x`` [..., H, W] over x[r+r0 .. r+r1, c+c0 .. c+c1] (inclusive, zeros outside).

    A summed-area table: O(1) per pixel whatever the window size. Integer inputs stay exact.
    """
    return window_sums(x, ((row_offsets, col_offsets),))[0]


def window_sums(x: jax.Array, windows) -> tuple[jax.Array, ...]:
    """``window_sum(x, rows, cols)`` for each ``(rows, cols)`` of ``windows``, read from one
    summed-area table of ``x`` [..., H, W] (padded for the widest of them)."""
    for rows, cols in windows:
        if rows[1] < rows[0] or cols[1] < cols[0]:
            raise ValueError(f"empty window rows {rows} cols {cols}")
    height, width = x.shape[-2:]
    lead = ((0, 0),) * (x.ndim - 2)
    # Row i of x sits at padded row i + pt; the leading zero row makes S[a] valid for a = -1.
    pt = max(0, -min(r[0] for r, _ in windows)) + 1
    pb = max(0, max(r[1] for r, _ in windows)) + 1
    pl = max(0, -min(c[0] for _, c in windows)) + 1
    pr = max(0, max(c[1] for _, c in windows)) + 1
    xp = jnp.pad(x, lead + ((pt, pb), (pl, pr)))
    sat = jnp.cumsum(jnp.cumsum(xp, axis=-2), axis=-1)

    def s(i, j):
        return sat[..., i:i + height, j:j + width]

    out = []
    for (r0, r1), (c0, c1) in windows:
        # rows r+r0 .. r+r1 of x are padded rows r+r0+pt .. r+r1+pt: sum = S[r+b] - S[r+a]
        a, b = r0 + pt - 1, r1 + pt
        c, d = c0 + pl - 1, c1 + pl
        out.append(s(b, d) - s(a, d) - s(b, c) + s(a, c))
    return tuple(out)


def band_matrix(n: int, lo: int, hi: int, dtype=jnp.float32) -> jax.Array:
    """[n, n] with 1 where lo <= column - row <= hi: ``band_matrix(n, lo, hi) @ x`` sums rows
    r + lo .. r + hi of x into row r (zeros outside)."""
    d = jnp.arange(n)[None, :] - jnp.arange(n)[:, None]
    return ((d >= lo) & (d <= hi)).astype(dtype)


def band_sum(mask: jax.Array, rows: tuple[int, int], cols) -> jax.Array:
    """Exact int32 sums of a 0/1 ``mask`` [..., H, W] over rows r + rows[0] .. r + rows[1] and,
    added together, the column ranges c + c0 .. c + c1 of ``cols`` (one (c0, c1) or several),
    zeros outside: ``window_sum`` as two matrix products, R @ mask @ C.

    The products run in bfloat16 with float32 sums, which is exact here: bfloat16 holds the
    integers up to 256, so the 0/1 mask and its column sums (at most the columns' total width,
    checked) pass unrounded, and float32 sums integers exactly up to 2^24."""
    cols = (cols,) if isinstance(cols[0], int) else tuple(cols)
    width = sum(c1 - c0 + 1 for c0, c1 in cols)
    if rows[1] < rows[0] or min(c1 - c0 for c0, c1 in cols) < 0:
        raise ValueError(f"band_sum: empty window rows {rows} cols {cols}")
    if width > 256 or rows[1] - rows[0] + 1 > 2 ** 24 // max(width, 1):
        raise ValueError(f"band_sum: the windows' {width} columns pass bfloat16's exact integers (256)")
    h, w = mask.shape[-2:]
    bf16, f32 = jnp.bfloat16, jnp.float32
    right = sum(band_matrix(w, c0, c1, f32) for c0, c1 in cols).T.astype(bf16)  # [W, W]
    left = band_matrix(h, rows[0], rows[1], bf16)  # [H, H]
    by_cols = jnp.matmul(mask.astype(bf16), right, preferred_element_type=f32).astype(bf16)
    return jnp.matmul(left, by_cols, preferred_element_type=f32).astype(jnp.int32)


def box_sum(x: jax.Array, kernel_hw: tuple[int, int]) -> jax.Array:
    """Sum of ``x`` [..., H, W] under a ``kh x kw`` box anchored like ``cv2.filter2D`` (zeros outside).

    The window of output (r, c) covers rows r - kh//2 .. r + kh - 1 - kh//2 (same for columns).
    """
    return window_sum(x, *box_offsets(kernel_hw))


def box_offsets(kernel_hw: tuple[int, int]) -> tuple[tuple[int, int], tuple[int, int]]:
    """((r0, r1), (c0, c1)): the ``window_sum`` offsets of a ``kh x kw`` box anchored like
    ``cv2.filter2D`` (rows -kh//2 .. kh - 1 - kh//2, the same for columns)."""
    kh, kw = kernel_hw
    return (-(kh // 2), kh - 1 - kh // 2), (-(kw // 2), kw - 1 - kw // 2)


def mask_box_corners(mask: jax.Array) -> jax.Array:
    """[H, W] bool -> [2, 2] int32 ((row0, col0), (row1, col1)): the first and last row and column
    holding a pixel of ``mask`` (((0, 0), (H - 1, W - 1)) when it is empty)."""
    height, width = mask.shape
    rows, cols = mask.any(1), mask.any(0)
    first = jnp.stack([jnp.argmax(rows), jnp.argmax(cols)])
    last = jnp.stack([height - 1 - jnp.argmax(rows[::-1]), width - 1 - jnp.argmax(cols[::-1])])
    return jnp.stack([first, last]).astype(jnp.int32)


def mask_centroids(masks: jax.Array) -> tuple[jax.Array, jax.Array]:
    """[O, H, W] bool -> ([O, 2] centroid (row, col) px, [O] pixel count); (0, 0) when empty."""
    h, w = masks.shape[-2:]
    m = masks.astype(jnp.float32)
    count = m.sum((-2, -1))
    grid = pixel_grid(h, w).reshape((1,) * (m.ndim - 2) + (h, w, 2))
    sums = jnp.stack([(m * grid[..., 0]).sum((-2, -1)), (m * grid[..., 1]).sum((-2, -1))], -1)
    return sums / jnp.maximum(count, 1.0)[..., None], count
