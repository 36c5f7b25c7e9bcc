"""Analytic synthetic observations (numpy) for tests and benchmarks: boxes and discs drawn
top-down with the project's pixel convention (``mjx_clutter.geometry``).

A shape is drawn at a pixel-space pose (row, col, yaw_rad); yaw rotates from +row towards +col,
exactly like a world yaw. Higher objects overwrite lower ones.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mjx_clutter import geometry
from mjx_clutter.types import Obs


@dataclasses.dataclass(frozen=True)
class Shape:
    """A box (half sizes along its own row/col axes) or a disc (radius = half_rc[0]); pixels."""

    row: float
    col: float
    yaw_rad: float = 0.0
    half_rc: tuple[float, float] = (10.0, 6.0)
    height_m: float = 0.05
    kind: str = "box"  # "box" | "disc"

    def moved(self, d_row: float, d_col: float, d_yaw: float) -> Shape:
        return dataclasses.replace(self, row=self.row + d_row, col=self.col + d_col,
                                   yaw_rad=self.yaw_rad + d_yaw)

    def mask(self, size: int) -> np.ndarray:
        rr, cc = np.meshgrid(np.arange(size, dtype=np.float64), np.arange(size, dtype=np.float64),
                             indexing="ij")
        dr, dc = rr - self.row, cc - self.col
        if self.kind == "disc":
            return dr * dr + dc * dc <= self.half_rc[0] ** 2
        c, s = np.cos(self.yaw_rad), np.sin(self.yaw_rad)
        u = c * dr + s * dc  # R(-yaw) applied to (dr, dc)
        v = -s * dr + c * dc
        return (np.abs(u) <= self.half_rc[0]) & (np.abs(v) <= self.half_rc[1])


def draw(shapes: list[Shape], size: int = geometry.IMAGE_SIZE) -> Obs:
    """Obs (numpy arrays) of the shapes; shape i is slot i (seg i + 1), colour Tableau-10 i."""
    colour = np.zeros((size, size, 3), np.uint8)
    depth = np.zeros((size, size), np.float32)
    seg = np.zeros((size, size), np.int32)
    order = sorted(range(len(shapes)), key=lambda i: shapes[i].height_m)
    for i in order:
        m = shapes[i].mask(size)
        colour[m] = geometry.TABLEAU10[i % 10]
        depth[m] = shapes[i].height_m
        seg[m] = i + 1
    return Obs(colour=colour, depth=depth, seg=seg)


def random_shapes(rng: np.random.Generator, num: int, size: int = geometry.IMAGE_SIZE,
                  margin_px: float = 30.0) -> list[Shape]:
    """``num`` random boxes/discs (2.2-5 cm sides, 2.2-5 cm tall) inside the image."""
    out = []
    margin_px = min(margin_px, size / 4)
    for _ in range(num):
        kind = "disc" if rng.random() < 0.25 else "box"
        half = tuple(rng.uniform(5.5, 12.5, 2))
        out.append(Shape(float(rng.uniform(margin_px, size - margin_px)),
                         float(rng.uniform(margin_px, size - margin_px)),
                         float(rng.uniform(-np.pi, np.pi)), half, float(rng.uniform(0.022, 0.05)), kind))
    return out


def iou(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    union = (a | b).sum()
    return float((a & b).sum() / union) if union else 1.0
