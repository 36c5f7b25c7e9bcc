"""Workspace, pixel and pose conventions shared by every module.

World frame: VFT's (PyBullet) frame. The table is the plane z = 0, the workspace is the
0.448 m square x in [0.276, 0.724], y in [-0.224, 0.224] (metres).

Images are top-down orthographic heightmaps of H x W = 224 x 224 pixels at 2 mm/px,
indexed ``image[row, col]`` with **row <-> x** and **col <-> y** (VFT's convention):

    x = X_MIN + (row + 0.5) * PIXEL_SIZE_M
    y = Y_MIN + (col + 0.5) * PIXEL_SIZE_M

A planar pose is ``(x_m, y_m, yaw_rad)``; yaw is about +z. In pixel space the same yaw
rotates ``(row, col)`` the way it rotates ``(x, y)`` because both axes map one to one.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

X_MIN, X_MAX = 0.276, 0.724
Y_MIN, Y_MAX = -0.224, 0.224
WORKSPACE_SIZE_M = 0.448
WORKSPACE_CENTRE = (0.5, 0.0)
PIXEL_SIZE_M = 0.002
IMAGE_SIZE = 224  # pixels per side
TABLE_Z = 0.0
OCCUPIED_DEPTH_M = 0.01  # a pixel is "on an object" above this height (DIPN's DEPTH_MIN)

# Tableau-10 in the order the originals assign them (object i gets colour i mod 10).
TABLEAU10 = np.array(
    [
        (78, 121, 167),  # blue   (VFT target)
        (89, 161, 79),  # green
        (156, 117, 95),  # brown
        (242, 142, 43),  # orange
        (237, 201, 72),  # yellow
        (186, 176, 172),  # gray
        (255, 87, 89),  # red
        (176, 122, 161),  # purple
        (118, 183, 178),  # cyan
        (255, 157, 167),  # pink
    ],
    dtype=np.uint8,
)


def world_to_pixel(xy_m):
    """[..., 2] world (x, y) metres -> [..., 2] continuous (row, col) pixels."""
    xy_m = jnp.asarray(xy_m)
    row = (xy_m[..., 0] - X_MIN) / PIXEL_SIZE_M - 0.5
    col = (xy_m[..., 1] - Y_MIN) / PIXEL_SIZE_M - 0.5
    return jnp.stack([row, col], axis=-1)


def pixel_to_world(rc_px):
    """[..., 2] (row, col) pixels (integer or continuous) -> [..., 2] world (x, y) metres."""
    rc_px = jnp.asarray(rc_px, dtype=jnp.float32)
    x = X_MIN + (rc_px[..., 0] + 0.5) * PIXEL_SIZE_M
    y = Y_MIN + (rc_px[..., 1] + 0.5) * PIXEL_SIZE_M
    return jnp.stack([x, y], axis=-1)


def pixel_centres_m(size: int = IMAGE_SIZE):
    """[size, size, 2] world (x, y) of every pixel centre."""
    idx = np.arange(size, dtype=np.float32)
    rr, cc = np.meshgrid(idx, idx, indexing="ij")
    return np.asarray(pixel_to_world(np.stack([rr, cc], -1)))


def in_workspace(xy_m, margin_m: float = 0.0):
    """[..., 2] -> [...] bool: inside the workspace shrunk by ``margin_m`` on every side."""
    xy_m = jnp.asarray(xy_m)
    return (
        (xy_m[..., 0] >= X_MIN + margin_m)
        & (xy_m[..., 0] <= X_MAX - margin_m)
        & (xy_m[..., 1] >= Y_MIN + margin_m)
        & (xy_m[..., 1] <= Y_MAX - margin_m)
    )


def wrap_angle(a):
    """Wrap radians to (-pi, pi]."""
    return -(jnp.mod(-jnp.asarray(a) + math.pi, 2 * math.pi) - math.pi)


def yaw_from_quat(quat_wxyz):
    """[..., 4] MuJoCo quaternions (w, x, y, z) -> [...] yaw about +z (radians)."""
    w, x, y, z = (quat_wxyz[..., i] for i in range(4))
    return jnp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_from_yaw(yaw):
    """[...] yaw (radians) -> [..., 4] quaternion (w, x, y, z)."""
    yaw = jnp.asarray(yaw)
    zeros = jnp.zeros_like(yaw)
    return jnp.stack([jnp.cos(yaw / 2), zeros, zeros, jnp.sin(yaw / 2)], axis=-1)


def tilt_from_quat(quat_wxyz):
    """[..., 4] quaternion -> [...] angle (radians) between the body z axis and world z."""
    w, x, y, z = (quat_wxyz[..., i] for i in range(4))
    zz = 1.0 - 2.0 * (x * x + y * y)  # (R @ e_z) . e_z
    return jnp.arccos(jnp.clip(zz, -1.0, 1.0))
