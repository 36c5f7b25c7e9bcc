"""The object library: VFT's seven blocks and DIPN's eight objects as unions of convex prisms.

Every object is one rigid body made of one or more convex *pieces*. A piece is a prism: a convex
polygon extruded along the body's z axis (an upright prism) or y axis (a lying one). Boxes are
emitted as MuJoCo ``box`` geoms; every other piece is a low-vertex convex mesh (MJX has no
cylinder-box or cylinder-mesh collision). The concave blocks are several boxes in one body.

The body frame is the centre of the object's bounding box; an object rests on the table with its
body z axis up and its centre at ``half_height_m``. Sizes are in metres and come from
``shared/reference/anchors-dipn-vft.md`` section 1.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np


@dataclasses.dataclass(frozen=True)
class Prism:
    """A convex prism in its body's frame.

    polygon: counter-clockwise 2D vertices of the cross-section, metres. For ``axis == "z"`` the
      coordinates are (x, y); for ``axis == "y"`` they are (x, z).
    axis: extrusion axis of the body frame, "z" or "y".
    half_length_m: half the extrusion length.
    offset_m: the piece's centre in the body frame.
    """

    polygon: tuple[tuple[float, float], ...]
    axis: str = "z"
    half_length_m: float = 0.0225
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def is_box(self) -> bool:
        p = np.asarray(self.polygon)
        if len(p) != 4:
            return False
        xs, ys = np.unique(np.round(p[:, 0], 9)), np.unique(np.round(p[:, 1], 9))
        return len(xs) == 2 and len(ys) == 2

    def box_half_sizes(self) -> np.ndarray:
        """[3] half extents along body x, y, z (boxes only)."""
        p = np.asarray(self.polygon)
        hu, hv = (p.max(0) - p.min(0)) / 2
        return np.array([hu, self.half_length_m, hv]) if self.axis == "y" else np.array(
            [hu, hv, self.half_length_m]
        )

    def box_centre(self) -> np.ndarray:
        p = np.asarray(self.polygon)
        cu, cv = (p.max(0) + p.min(0)) / 2
        c = np.array([cu, 0.0, cv]) if self.axis == "y" else np.array([cu, cv, 0.0])
        return c + np.asarray(self.offset_m)

    def vertices(self) -> np.ndarray:
        """[2V, 3] vertices in the body frame."""
        p = np.asarray(self.polygon, dtype=np.float64)
        h = self.half_length_m
        out = []
        for s in (-h, h):
            if self.axis == "z":
                out.append(np.stack([p[:, 0], p[:, 1], np.full(len(p), s)], -1))
            else:
                out.append(np.stack([p[:, 0], np.full(len(p), s), p[:, 1]], -1))
        return np.concatenate(out) + np.asarray(self.offset_m)

    def halfplanes(self) -> np.ndarray:
        """[F, 4] (nx, ny, nz, d): the piece is {p : n . p <= d} in the body frame."""
        p = np.asarray(self.polygon, dtype=np.float64)
        rows = []
        for i in range(len(p)):
            e = p[(i + 1) % len(p)] - p[i]
            n2 = np.array([e[1], -e[0]]) / np.linalg.norm(e)  # outward for CCW polygons
            d2 = n2 @ p[i]
            n = np.array([n2[0], n2[1], 0.0]) if self.axis == "z" else np.array([n2[0], 0.0, n2[1]])
            rows.append([*n, d2])
        cap = np.array([0.0, 0.0, 1.0]) if self.axis == "z" else np.array([0.0, 1.0, 0.0])
        rows.append([*cap, self.half_length_m])
        rows.append([*(-cap), self.half_length_m])
        hp = np.asarray(rows)
        hp[:, 3] += hp[:, :3] @ np.asarray(self.offset_m)
        return hp

    def volume(self) -> float:
        p = np.asarray(self.polygon)
        x, y = p[:, 0], p[:, 1]
        area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
        return area * 2 * self.half_length_m


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """One library object.

    name: library name (``vft/cube``...).
    pieces: its convex prisms.
    size_m: bounding box (x, y, z) in the body frame.
    source_names: file names that map to it in the benchmark scene files (their frames:
      ``scenes.SHAPE_TO_BODY``).
    """

    name: str
    pieces: tuple[Prism, ...]
    size_m: tuple[float, float, float]
    source_names: tuple[str, ...] = ()

    @property
    def half_height_m(self) -> float:
        return self.size_m[2] / 2


def _rect(sx: float, sy: float, cx: float = 0.0, cy: float = 0.0) -> tuple:
    hx, hy = sx / 2, sy / 2
    return ((cx - hx, cy - hy), (cx + hx, cy - hy), (cx + hx, cy + hy), (cx - hx, cy + hy))


def _ngon(radius: float, n: int) -> tuple:
    return tuple(
        (radius * math.cos(2 * math.pi * i / n), radius * math.sin(2 * math.pi * i / n))
        for i in range(n)
    )


def _half_disc(radius: float, segments: int) -> tuple:
    """Counter-clockwise half disc bulging towards +v, its bounding box centred on the origin
    (u in [-r, r], v in [-r/2, r/2])."""
    return tuple(
        (radius * math.cos(math.pi * i / segments), radius * math.sin(math.pi * i / segments) - radius / 2)
        for i in range(segments + 1)
    )


def _triangle(base: float, height: float) -> tuple:
    return ((-base / 2, -height / 2), (base / 2, -height / 2), (0.0, height / 2))


def _box(sx: float, sy: float, sz: float) -> tuple[Prism, ...]:
    return (Prism(_rect(sx, sy), "z", sz / 2),)


def _notched(sx: float, sy: float, sz: float, notch_x: float, notch_y: float) -> tuple[Prism, ...]:
    """A block sx by sy with a notch_x by notch_y notch centred on its +y side (three boxes)."""
    back_y = sy - notch_y
    side_x = (sx - notch_x) / 2
    back = Prism(_rect(sx, back_y, 0.0, -sy / 2 + back_y / 2), "z", sz / 2)
    left = Prism(_rect(side_x, notch_y, -sx / 2 + side_x / 2, sy / 2 - notch_y / 2), "z", sz / 2)
    right = Prism(_rect(side_x, notch_y, sx / 2 - side_x / 2, sy / 2 - notch_y / 2), "z", sz / 2)
    return (back, left, right)


CYLINDER_SIDES = 16  # 32 vertices: MJX's mesh-mesh limit
H_VFT = 0.045

VFT_OBJECTS = (
    ObjectSpec("vft/cube", _box(0.045, 0.045, H_VFT), (0.045, 0.045, H_VFT), ("cube.urdf",)),
    ObjectSpec("vft/rect", _box(0.045, 0.09, H_VFT), (0.045, 0.09, H_VFT), ("rect.urdf",)),
    ObjectSpec("vft/half_cube", _box(0.0225, 0.045, H_VFT), (0.0225, 0.045, H_VFT), ("half-cube.urdf",)),
    ObjectSpec(
        "vft/cylinder",
        (Prism(_ngon(0.022, CYLINDER_SIDES), "z", H_VFT / 2),),
        (0.044, 0.044, H_VFT),
        ("cylinder.urdf",),
    ),
    ObjectSpec(
        "vft/half_cylinder",
        (Prism(_half_disc(0.022, 8), "z", H_VFT / 2),),
        (0.044, 0.022, H_VFT),
        ("half-cylinder.urdf",),
    ),
    ObjectSpec(
        "vft/triangle",
        (Prism(_triangle(0.09, 0.045), "z", H_VFT / 2),),
        (0.09, 0.045, H_VFT),
        ("triangle.urdf",),
    ),
    ObjectSpec(
        "vft/concave",
        _notched(0.09, 0.045, H_VFT, 0.045, 0.0225),
        (0.09, 0.045, H_VFT),
        ("concave.urdf",),
    ),
)

# DIPN's objects/object set, in the pose they rest in on the table (long side along body x).
DIPN_OBJECTS = (
    ObjectSpec("dipn/triangle", (Prism(_triangle(0.10, 0.05), "z", 0.025),), (0.10, 0.05, 0.05), ("0.obj",)),
    ObjectSpec("dipn/concave", _notched(0.10, 0.05, 0.05, 0.05, 0.025), (0.10, 0.05, 0.05), ("1.obj",)),
    ObjectSpec("dipn/square", _box(0.05, 0.05, 0.025), (0.05, 0.05, 0.025), ("2.obj",)),
    ObjectSpec("dipn/thin_rect", _box(0.10, 0.05, 0.025), (0.10, 0.05, 0.025), ("3.obj",)),
    ObjectSpec("dipn/cube", _box(0.05, 0.05, 0.05), (0.05, 0.05, 0.05), ("4.obj",)),
    ObjectSpec("dipn/rect", _box(0.10, 0.05, 0.05), (0.10, 0.05, 0.05), ("6.obj",)),
    ObjectSpec(
        "dipn/half_cylinder",
        (Prism(_half_disc(0.025, 8), "y", 0.02),),
        (0.05, 0.04, 0.025),
        ("7.obj",),
    ),
    ObjectSpec(
        "dipn/cylinder",
        (Prism(_ngon(0.024, CYLINDER_SIDES), "z", 0.025),),
        (0.048, 0.048, 0.05),
        ("8.obj",),
    ),
)

LIBRARY: dict[str, ObjectSpec] = {o.name: o for o in VFT_OBJECTS + DIPN_OBJECTS}


def get(name: str) -> ObjectSpec:
    try:
        return LIBRARY[name]
    except KeyError:
        raise KeyError(f"unknown object {name!r}; the library has: {', '.join(LIBRARY)}") from None


def by_source_name(file_name: str) -> ObjectSpec | None:
    """The library object a benchmark file's mesh/URDF name stands for, or None."""
    base = file_name.strip().split("/")[-1]
    for spec in LIBRARY.values():
        if base in spec.source_names:
            return spec
    return None
