"""Picture a dataset: an image grid of samples.

    python -m mjx_clutter.view_data data/push --num 16 --out push.png
    python -m mjx_clutter.view_data data/grasp --num 16 --out grasp.png

Push samples: the scene before (re-rendered from ``qpos_before``) and after (objects moved to
``pose_after``) side by side, with the push arrow. Grasp samples: the stored observation with
the jaw line at the grasp pixel, green for success, red for failure.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import jax.numpy as jnp
import numpy as np
import tyro

from mjx_clutter import dataset as ds
from mjx_clutter import geometry, render
from mjx_clutter.world import dataset_world


@dataclasses.dataclass(frozen=True)
class ViewConfig:
    folder: tyro.conf.Positional[str]
    num: int = 16
    columns: int = 4
    seed: int = 0
    out: str = "samples.png"


def _bgr(colour_hw3) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(colour_hw3)[:, :, ::-1]).copy()


def _px(xy_m) -> tuple[int, int]:
    r, c = np.asarray(geometry.world_to_pixel(np.asarray(xy_m, np.float32)))
    return int(round(c)), int(round(r))  # cv2 points are (x = col, y = row)


def push_tile(world, s: dict) -> np.ndarray:
    before = render.render_qpos(world, s["qpos_before"], s["active"], s["colour"])
    after = render.render_planar(world, jnp.asarray(s["pose_after"]), s["active"], s["colour"])
    a, b = _bgr(before.colour), _bgr(after.colour)
    start = s["push_start_xy_m"]
    end = start + s["push_length_m"] * np.array([math.cos(s["push_angle_rad"]), math.sin(s["push_angle_rad"])])
    for img in (a, b):
        cv2.arrowedLine(img, _px(start), _px(end), (255, 255, 255), 1, tipLength=0.25)
    cv2.putText(b, "random" if s["random_push"] else "candidate", (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                (200, 200, 200), 1)
    return np.concatenate([a, np.full((a.shape[0], 2, 3), 90, np.uint8), b], 1)


def grasp_tile(world, s: dict) -> np.ndarray:
    seg = s["seg"].astype(np.int32)
    palette = np.concatenate([np.zeros((1, 3), np.uint8), s["colour"]])
    img = _bgr(palette[seg])
    r, c = s["grasp_pixel"]
    ang = float(s["grasp_rotation"]) * math.pi / 8
    centre = geometry.pixel_to_world(np.array([r, c]))
    d = 0.0425 * np.array([math.cos(ang), math.sin(ang)])
    ok = bool(s["success"])
    cv2.line(img, _px(np.asarray(centre) - d), _px(np.asarray(centre) + d), (0, 255, 0) if ok else (0, 0, 255), 2)
    cv2.putText(img, f"{'lifted' if ok else 'failed'} z={float(s['grasp_z_m']) * 100:.1f}cm", (4, 12),
                cv2.FONT_HERSHEY_SIMPLEX, 0.35, (200, 200, 200), 1)
    return img


def grid(cfg: ViewConfig) -> np.ndarray:
    data = ds.Dataset(cfg.folder)
    world = dataset_world(data.manifest)
    idx = np.sort(np.random.default_rng(cfg.seed).choice(len(data), min(cfg.num, len(data)), replace=False))
    samples = data.gather(idx)
    tile = push_tile if data.manifest["kind"] == "push" else grasp_tile
    tiles = [tile(world, {k: v[i] for k, v in samples.items()}) for i in range(len(idx))]
    canvas = tile_grid(tiles, cfg.columns)
    cv2.imwrite(cfg.out, canvas)
    return canvas


def tile_grid(tiles: list[np.ndarray], columns: int) -> np.ndarray:
    """Equal-size BGR tiles laid out row by row, ``columns`` per row, on a dark canvas (4 px gaps)."""
    h, w = tiles[0].shape[:2]
    cols = min(columns, len(tiles))
    rows = math.ceil(len(tiles) / cols)
    canvas = np.full((rows * (h + 4), cols * (w + 4), 3), 40, np.uint8)
    for i, t in enumerate(tiles):
        y, x = (i // cols) * (h + 4), (i % cols) * (w + 4)
        canvas[y : y + h, x : x + w] = t
    return canvas


if __name__ == "__main__":
    c = tyro.cli(ViewConfig)
    grid(c)
    print(f"wrote {c.out}")
