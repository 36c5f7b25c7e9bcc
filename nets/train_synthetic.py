"""Synthetic samples in the datagen push / grasp formats (no physics), for tests and benchmarks.

Objects rest flat; push targets follow a simple rule, grasp labels a visible box. Cheap to make
and learnable, so a training loop can be checked in seconds.
"""

from __future__ import annotations

import numpy as np

from mjx_clutter import geometry


def push_fields(n: int, num_slots: int, seed: int = 0) -> dict:
    """Flat objects; the ones within 6 cm of the push line's end slide 3 cm along the push."""
    rng = np.random.default_rng(seed)
    o = num_slots
    xy = rng.uniform([geometry.X_MIN + 0.12, geometry.Y_MIN + 0.12], [geometry.X_MAX - 0.12, geometry.Y_MAX - 0.12],
                     (n, o, 2))
    yaw = rng.uniform(-np.pi, np.pi, (n, o))
    active = rng.uniform(size=(n, o)) < 0.8
    active[:, 0] = True
    quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], -1)
    z = np.full((n, o, 1), 0.025)
    angle = rng.uniform(-np.pi, np.pi, n).astype(np.float32)
    d = np.stack([np.cos(angle), np.sin(angle)], -1)
    start = xy[:, 0] - 0.05 * d
    end = start + 0.074 * d
    near = (np.linalg.norm(xy - end[:, None], axis=-1) < 0.06) & active
    after = xy + near[..., None] * 0.03 * d[:, None]
    return dict(
        qpos_before=np.concatenate([xy, z, quat], -1).astype(np.float32),
        pose_before=np.concatenate([xy, yaw[..., None]], -1).astype(np.float32),
        pose_after=np.concatenate([after, yaw[..., None] + 0.2 * near[..., None]], -1).astype(np.float32),
        active=active, colour=rng.integers(60, 255, (n, o, 3)).astype(np.uint8),
        push_start_xy_m=start.astype(np.float32), push_angle_rad=angle,
        push_length_m=np.full(n, 0.074, np.float32), push_z_m=np.full(n, 0.01, np.float32),
        random_push=np.zeros(n, bool), random_scene=np.zeros(n, bool))


def grasp_fields(n: int, num_slots: int, seed: int = 0) -> dict:
    """One box per image; grasps at its centre succeed, grasps on the table fail."""
    rng = np.random.default_rng(seed)
    depth = np.zeros((n, 224, 224), np.float16)
    seg = np.zeros((n, 224, 224), np.uint8)
    pix = np.zeros((n, 2), np.int16)
    success = rng.uniform(size=n) < 0.5
    for i in range(n):
        r, c = rng.integers(60, 164, 2)
        depth[i, r - 12:r + 12, c - 8:c + 8] = 0.05
        seg[i, r - 12:r + 12, c - 8:c + 8] = 1
        pix[i] = (r, c) if success[i] else rng.integers(10, 40, 2)
    colour = np.tile(np.array([[200, 80, 40]], np.uint8), (n, num_slots, 1))
    # the slots past the box's are never drawn: their colours make each sample its own scene
    # (dataset.scene_keys), as the scene maker's draws do
    colour[:, 1:] = np.random.default_rng([seed, 1]).integers(60, 255, (n, num_slots - 1, 3))
    return dict(depth=depth, seg=seg, colour=colour,
                qpos_before=np.zeros((n, num_slots, 7), np.float32), active=np.ones((n, num_slots), bool),
                grasp_pixel=pix, grasp_rotation=rng.integers(0, 16, n).astype(np.int8),
                grasp_z_m=np.full(n, 0.01, np.float32), success=success,
                grasped_slot=np.where(success, 0, -1).astype(np.int8))
