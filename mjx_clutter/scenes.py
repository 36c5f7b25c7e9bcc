"""Scenes: benchmark-file loader, our scene-file format, random-drop and packed generators.

Scene files (the originals' format, and ours): one object per line, 10 whitespace-separated
columns ``name r g b x y z rx ry rz``: a name, colour in [0, 1], position in metres, Euler
angles in radians. ``#`` starts a comment; a line ``# target N`` marks object line N (0-based)
as the retrieval target. Names are library names (``vft/cube``) or the originals' file names
(``cube.urdf``, ``4.obj``). Frames:

* ``vft``: VFT/PyBullet and ours, x in [0.276, 0.724]. Angles are PyBullet's
  (``getQuaternionFromEuler``: roll about x, then pitch about y, then yaw about z, fixed axes).
  In VFT files line 1 is the target.
* ``dipn`` and ``vpg``: DIPN/VPG/go-PG (CoppeliaSim), x in [-0.724, -0.276]; we shift x by +1 m.
  Angles are CoppeliaSim's absolute Euler angles (``R = Rx(a) Ry(b) Rz(g)``) of each shape's own
  frame, which CoppeliaSim places at the centre of the mesh's bounding box and, for VPG's meshes,
  re-orients. The two differ in the meshes: ``dipn`` is DIPN's ``objects/object`` set, ``vpg`` is
  VPG's ``objects/blocks`` set, which go-PG uses too. :data:`SHAPE_TO_BODY` maps each shape frame to
  our body frame; the objects keep their full 3D pose (some lie on a side, stand on an end, or rest
  on another object), are lifted out of the table where our shape differs from theirs, and are
  set exactly level where they are within 6 degrees of a resting pose.
* ``coppelia``: ``dipn`` if the file's path has a ``dipn`` folder, else whichever of the two
  leaves the objects resting on the table (the lower summed height error), ``vpg`` on a tie.
* ``auto`` (default): ``coppelia`` if any x is negative, else ``vft``.

Lines whose object lies outside the workspace are dropped, as the originals do.
"""

from __future__ import annotations

import functools
import math
import os
from typing import Literal, NamedTuple, get_args

import jax
import jax.numpy as jnp
import numpy as np

from mjx_clutter import geometry
from mjx_clutter import objects as objlib
from mjx_clutter.state import Scene, empty_scene
from mjx_clutter.world import World

_BENCH_ROOT_ENV = "MJX_CLUTTER_BENCHMARKS"


class SceneFileError(ValueError):
    """A scene file that cannot be read; the message names file, line and problem."""


def _euler_pybullet(r, p, y) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _euler_coppelia(a, b, g) -> np.ndarray:
    ca, sa, cb, sb, cg, sg = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(g), math.sin(g)
    rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rz = np.array([[cg, -sg, 0], [sg, cg, 0], [0, 0, 1]])
    return rx @ ry @ rz


# Shape frame -> our body frame, per CoppeliaSim mesh set: v_body = M @ v_shape (rows: body x, y,
# z in shape axes); identity where absent. Found from the benchmark files themselves: of the 24
# axis-aligned rotations, these put every object's lowest point on the table (or on the object it
# rests on) and leave the scenes' footprints free of overlaps; `python -m mjx_clutter.shape_frames`
# re-derives them (tests/test_world.py checks that it agrees). Where DIPN's
# meshes are stored (1.obj: notch opening to +x, long along z; 7.obj: flat face up) they agree.
SHAPE_TO_BODY: dict[str, dict[str, tuple]] = {
    "dipn": {
        "0.obj": ((1, 0, 0), (0, -1, 0), (0, 0, -1)),
        "1.obj": ((0, 0, 1), (1, 0, 0), (0, 1, 0)),
        "7.obj": ((1, 0, 0), (0, -1, 0), (0, 0, -1)),
    },
    "vpg": {
        "0.obj": ((0, 0, 1), (1, 0, 0), (0, 1, 0)),
        "1.obj": ((0, 0, 1), (-1, 0, 0), (0, -1, 0)),
        "2.obj": ((0, 1, 0), (0, 0, 1), (1, 0, 0)),
        "6.obj": ((0, 0, 1), (1, 0, 0), (0, 1, 0)),
        "7.obj": ((0, 0, 1), (0, 1, 0), (-1, 0, 0)),
        "8.obj": ((0, 1, 0), (0, 0, 1), (1, 0, 0)),
    },
}
COPPELIA_SHIFT_M = np.array([1.0, 0.0, 0.0])  # CoppeliaSim's workspace -> ours
_TABLE_GAP_M = 5e-4  # objects on the table start this far above it
_ON_TABLE_M = 3e-3  # a lowest point at most this high is on the table
_LEVEL_TOL_RAD = 0.1


def _body_vertices(spec: objlib.ObjectSpec) -> np.ndarray:
    return np.concatenate([p.vertices() for p in spec.pieces])


def _level(rot: np.ndarray) -> np.ndarray:
    """``rot`` turned by the least rotation that makes its most vertical body axis exactly vertical,
    where that axis is within ``_LEVEL_TOL_RAD`` of vertical; else ``rot``."""
    k = int(np.argmax(np.abs(rot[2])))
    a = rot[:, k] * np.sign(rot[2, k])
    if a[2] < math.cos(_LEVEL_TOL_RAD):
        return rot
    axis = np.cross(a, [0.0, 0.0, 1.0])
    s, c = np.linalg.norm(axis), a[2]
    if s < 1e-12:
        return rot
    kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]]) / s
    turn = np.eye(3) + s * kx + (1 - c) * (kx @ kx)
    return turn @ rot


def lowest_offset_m(spec: objlib.ObjectSpec, rot: np.ndarray) -> float:
    """Height (m) of the lowest point of ``spec`` turned by ``rot`` [3, 3], relative to its centre."""
    return float(np.min(_body_vertices(spec) @ rot.T, axis=0)[2])


def _rest_height(spec: objlib.ObjectSpec, rot: np.ndarray, z_file: float) -> float:
    """Centre height (m) for an object turned by ``rot`` whose file puts its centre at ``z_file``.

    An object whose lowest point is at most ``_ON_TABLE_M`` above the table (or below it) starts
    ``_TABLE_GAP_M`` above it; one higher up (on another object) keeps its height."""
    low = lowest_offset_m(spec, rot)
    if z_file + low <= _ON_TABLE_M:
        return _TABLE_GAP_M - low
    return float(z_file)


def _coppelia_rotation(source_name: str, eul: np.ndarray, mesh_set: str) -> np.ndarray:
    """Our body's rotation for a CoppeliaSim line: its shape frame mapped by SHAPE_TO_BODY."""
    m = np.asarray(SHAPE_TO_BODY[mesh_set].get(source_name.strip().split("/")[-1], np.eye(3)), np.float64)
    return _euler_coppelia(*eul) @ m.T


def _on_table(xyz: np.ndarray) -> bool:
    """Inside the workspace and not parked below the table, as the originals count objects."""
    inside = geometry.X_MIN <= xyz[0] <= geometry.X_MAX and geometry.Y_MIN <= xyz[1] <= geometry.Y_MAX
    return bool(inside and xyz[2] >= -0.05)


def _coppelia_mesh_set(path: str, rows) -> str:
    parts = os.path.normpath(os.path.abspath(path)).split(os.sep)
    if "dipn" in parts:
        return "dipn"
    err = {}
    for ms in ("vpg", "dipn"):
        lows = [lowest_offset_m(r.spec, _coppelia_rotation(r.source, r.eul, ms)) + r.xyz[2]
                for r in rows if _on_table(r.xyz + COPPELIA_SHIFT_M)]
        err[ms] = float(np.sum(np.abs(np.asarray(lows) - 0.001)))
    return "dipn" if err["dipn"] < err["vpg"] - 1e-4 else "vpg"


def _mat_to_quat(r: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(r, np.float64).reshape(-1))
    return q


Frame = Literal["auto", "vft", "coppelia", "dipn", "vpg"]


class _Row(NamedTuple):
    """One object line of a scene file, as written (file frame, file angles)."""

    line: int
    spec: objlib.ObjectSpec
    rgb: np.ndarray
    xyz: np.ndarray
    eul: np.ndarray
    source: str


def _read_rows(path: str) -> tuple[list[_Row], int | None]:
    """The object lines of a scene file and its ``# target`` line (or None); SceneFileError on
    any problem, naming file and line."""
    try:
        with open(path) as f:
            lines = f.read().splitlines()
    except OSError as e:
        raise SceneFileError(f"{path}: cannot read scene file ({e.strerror})") from None
    rows, target_line = [], None
    for n, raw in enumerate(lines, 1):
        text = raw.split("#", 1)[0].strip()
        comment = raw.split("#", 1)[1].strip() if "#" in raw else ""
        if comment.startswith("target"):
            parts = comment.split()
            if len(parts) != 2 or not parts[1].lstrip("-").isdigit():
                raise SceneFileError(f"{path}:{n}: expected '# target N' with N an object line index")
            target_line = int(parts[1])
        if not text:
            continue
        cols = text.split()
        if len(cols) != 10:
            raise SceneFileError(f"{path}:{n}: expected 10 columns (name r g b x y z rx ry rz), got {len(cols)}")
        spec = objlib.LIBRARY.get(cols[0]) or objlib.by_source_name(cols[0])
        if spec is None:
            known = sorted({s for o in objlib.LIBRARY.values() for s in o.source_names} | set(objlib.LIBRARY))
            raise SceneFileError(f"{path}:{n}: unknown object {cols[0]!r}; known names: {', '.join(known)}")
        try:
            vals = [float(c) for c in cols[1:]]
        except ValueError:
            raise SceneFileError(f"{path}:{n}: columns 2-10 must be numbers, got {' '.join(cols[1:])!r}") from None
        if not all(math.isfinite(v) for v in vals):
            raise SceneFileError(f"{path}:{n}: non-finite number")
        rgb = vals[0:3]
        if not all(-1e-6 <= c <= 1 + 1e-6 for c in rgb):
            raise SceneFileError(f"{path}:{n}: colour must be in [0, 1], got {rgb}")
        rows.append(_Row(n, spec, np.array(rgb), np.array(vals[3:6]), np.array(vals[6:9]), cols[0]))
    if not rows:
        raise SceneFileError(f"{path}: no objects")
    return rows, target_line


def parse_scene_file(path: str, frame: Frame = "auto"):
    """Read a scene file into a list of objects (no pool yet).

    Returns (objects, target) where objects is a list of dicts with keys name, colour (uint8
    [3]), pos_m [3], quat [4], line; and target is an index into that list or -1.
    Raises :class:`SceneFileError` naming the file and line on any problem.
    """
    rows, target_line = _read_rows(path)
    if frame not in get_args(Frame):
        raise SceneFileError(f"{path}: unknown frame {frame!r}; one of {', '.join(get_args(Frame))}")
    if frame == "auto":
        frame = "coppelia" if any(r.xyz[0] < 0 for r in rows) else "vft"
    if frame == "coppelia":
        frame = _coppelia_mesh_set(path, rows)
    is_vft_file = all(r.spec.name.startswith("vft/") for r in rows) and frame == "vft"
    coppelia = frame in ("dipn", "vpg")
    objects = []
    for idx, (n, spec, rgb, xyz, eul, source) in enumerate(rows):
        if coppelia:
            xyz = xyz + COPPELIA_SHIFT_M
        if not _on_table(xyz):
            continue  # the originals park unused objects outside the workspace
        if coppelia:
            rot = _level(_coppelia_rotation(source, eul, frame))
        elif abs(eul[0]) < 0.1 and abs(eul[1]) < 0.1:
            rot = _euler_pybullet(0.0, 0.0, eul[2])
        else:
            rot = _euler_pybullet(*eul)
        quat, z = _mat_to_quat(rot), _rest_height(spec, rot, float(xyz[2]))
        objects.append(
            dict(
                name=spec.name,
                colour=np.round(rgb * 255).astype(np.uint8),
                pos_m=np.array([xyz[0], xyz[1], z]),
                quat=quat,
                line=n,
                index=idx,
            )
        )
    if target_line is None:
        target_line = 0 if is_vft_file else -1
    target = next((i for i, o in enumerate(objects) if o["index"] == target_line), -1)
    if target_line >= 0 and target < 0:
        raise SceneFileError(f"{path}: target object {target_line} is missing or outside the workspace")
    return objects, target


def scene_from_objects(world: World, objects, target: int = -1, where: str = "scene") -> Scene:
    """Assign objects to free slots of the same type. Raises ValueError if the pool is too small."""
    scene = empty_scene(world)
    pos, quat = np.array(scene.pos_m), np.array(scene.quat)
    active, colour = np.zeros(world.num_slots, bool), np.zeros((world.num_slots, 3), np.uint8)
    target_slot = -1
    for i, o in enumerate(objects):
        free = [s for s, n in enumerate(world.slot_names) if n == o["name"] and not active[s]]
        if not free:
            need = sum(1 for q in objects if q["name"] == o["name"])
            raise ValueError(
                f"{where}: needs {need} x {o['name']} but the pool has {world.pool.capacity(o['name'])}; "
                f"use a larger pool (e.g. --pool vft or dipn)"
            )
        s = free[0]
        active[s], pos[s], quat[s], colour[s] = True, o["pos_m"], o["quat"], o["colour"]
        if i == target:
            target_slot = s
    return Scene(jnp.asarray(pos, jnp.float32), jnp.asarray(quat, jnp.float32), jnp.asarray(active),
                 jnp.asarray(colour), jnp.asarray(target_slot, jnp.int32))


def load_scene(world: World, path: str, frame: Frame = "auto") -> Scene:
    """A scene file on ``world``'s pool (objects resting at their file poses, not yet settled)."""
    objects, target = parse_scene_file(path, frame)
    return scene_from_objects(world, objects, target, where=path)


def _euler_from_quat(quat) -> tuple[float, float, float]:
    """PyBullet (roll, pitch, yaw) of a wxyz quaternion, yaw = 0 at pitch +-90 degrees."""
    import mujoco

    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, np.asarray(quat, np.float64))
    r = r.reshape(3, 3)
    pitch = math.atan2(-r[2, 0], math.hypot(r[0, 0], r[1, 0]))
    if math.hypot(r[0, 0], r[1, 0]) < 1e-7:  # R = Ry(pitch) Rx(roll)
        sp = math.copysign(1.0, -r[2, 0])
        return math.atan2(sp * r[0, 1], sp * r[0, 2]), pitch, 0.0
    return math.atan2(r[2, 1], r[2, 2]), pitch, math.atan2(r[1, 0], r[0, 0])


def write_scene_file(path: str, world: World, scene: Scene) -> None:
    """Write a scene in our format (library names, our frame, ``# target``)."""
    scene = jax.tree.map(np.asarray, scene)
    lines = ["# mjx-clutter scene: name r g b x y z roll pitch yaw (metres, radians, vft frame)"]
    rows = []
    for s in np.flatnonzero(scene.active):
        roll, pitch, yaw = _euler_from_quat(scene.quat[s])
        rgb = scene.colour[s] / 255.0
        rows.append((s, f"{world.slot_names[s]} {rgb[0]:.6f} {rgb[1]:.6f} {rgb[2]:.6f} "
                        f"{scene.pos_m[s][0]:.6f} {scene.pos_m[s][1]:.6f} {scene.pos_m[s][2]:.6f} "
                        f"{roll:.9f} {pitch:.9f} {yaw:.9f}"))
    if int(scene.target) >= 0:
        lines.append(f"# target {[s for s, _ in rows].index(int(scene.target))}")
    lines += [r for _, r in rows]
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


# --- benchmark sets ---------------------------------------------------------------------------

def benchmarks_root() -> str:
    """The folder of the original benchmark files: $MJX_CLUTTER_BENCHMARKS or ../shared/benchmarks."""
    env = os.environ.get(_BENCH_ROOT_ENV)
    if env:
        return env
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    for cand in (os.path.join(here, "..", "shared", "benchmarks"), os.path.join(here, "shared", "benchmarks")):
        if os.path.isdir(cand):
            return os.path.normpath(cand)
    raise FileNotFoundError(
        f"benchmark scene files not found; set ${_BENCH_ROOT_ENV} to the folder holding vft/, dipn/, ..."
    )


SCENE_SETS = {
    "vft-simple": ("vft/test-cases/simple", "testo*.txt"),
    "vft-hard": ("vft/test-cases", "test*.txt"),
    "dipn-hard": ("dipn/simulation/test-cases", "new-*.txt"),
    "vpg-hard": ("visual-pushing-grasping/simulation/test-cases", "test-10-obj-*.txt"),
    "gopg": ("Efficient_goal-oriented_push-grasping_synergy/simulation/test-cases", "test-10-obj-*.txt"),
}

# go-PG's goal object per case (line index), from its README.
GOPG_TARGETS = {0: 4, 1: 7, 2: 8, 3: 7, 4: 7, 5: 3, 6: 1, 7: 7, 8: 5, 9: 9}


def scene_set_files(name: str) -> list[str]:
    """Sorted files of a named benchmark set, or of a user's file or folder."""
    import glob

    if name in SCENE_SETS:
        sub, pattern = SCENE_SETS[name]
        files = sorted(glob.glob(os.path.join(benchmarks_root(), sub, pattern)))
    elif os.path.isdir(name):
        files = sorted(glob.glob(os.path.join(name, "*.txt")))
    elif os.path.isfile(name):
        files = [name]
    else:
        raise FileNotFoundError(f"{name!r} is neither a scene set ({', '.join(SCENE_SETS)}) nor a file/folder")
    if not files:
        raise FileNotFoundError(f"no scene files for {name!r}")
    return files


# --- generators (jittable) ----------------------------------------------------------------------

def _random_colours(key, o):
    idx = jax.random.permutation(key, jnp.arange(o)) % 10
    return jnp.asarray(geometry.TABLEAU10)[idx]


def _choose_slots(key, world: World, num_objects):
    """[O] bool with ``num_objects`` (traced ok) slots chosen uniformly."""
    rank = jnp.argsort(jax.random.uniform(key, (world.num_slots,)))
    order = jnp.argsort(rank)
    return order < num_objects


def random_drop_scene(key, world: World, num_objects, shrink_m: float = 0.1, random_orientation: bool = False,
                      layer_m: float = 0.06) -> Scene:
    """N objects above the workspace shrunk by ``shrink_m``, to be settled by physics.

    Objects whose footprints overlap are stacked in layers ``layer_m`` apart, so the drop starts
    from a non-penetrating configuration. With ``random_orientation`` (as the originals' GN data)
    the orientation is uniform; otherwise objects fall flat with a uniform yaw.
    """
    k_slot, k_xy, k_rot, k_col = jax.random.split(key, 4)
    o = world.num_slots
    active = _choose_slots(k_slot, world, num_objects)
    lo = jnp.array([geometry.X_MIN + shrink_m, geometry.Y_MIN + shrink_m])
    hi = jnp.array([geometry.X_MAX - shrink_m, geometry.Y_MAX - shrink_m])
    xy = jax.random.uniform(k_xy, (o, 2), minval=lo, maxval=hi)
    if random_orientation:
        q = jax.random.normal(k_rot, (o, 4))
        quat = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    else:
        quat = geometry.quat_from_yaw(jax.random.uniform(k_rot, (o,), minval=-math.pi, maxval=math.pi))
    radius = jnp.asarray(np.linalg.norm(world.size_m, axis=-1) / 2)
    half = jnp.asarray(world.size_m.max(-1) / 2 if random_orientation else world.half_height_m)

    def place(heights, i):
        d = jnp.linalg.norm(xy - xy[i], axis=-1)
        overlap = (d < radius + radius[i]) & active & (jnp.arange(o) < i)
        base = jnp.max(jnp.where(overlap, heights + layer_m, 0.0))
        z = base + jnp.where(active[i], half[i], 0.0)
        return heights.at[i].set(jnp.where(active[i], z + half[i], 0.0)), z

    _, z = jax.lax.scan(place, jnp.zeros(o), jnp.arange(o))
    pos = jnp.concatenate([xy, (z + 0.002)[:, None]], -1)
    return Scene(pos.astype(jnp.float32), quat.astype(jnp.float32), active, _random_colours(k_col, o),
                 jnp.asarray(-1, jnp.int32))


def packed_scene(key, world: World, num_objects, attempts: int = 12, gap_m: float = 0.001) -> Scene:
    """VFT-style packed clutter: objects attached edge to edge, then rotated and shifted at random.

    Objects are laid out axis-aligned in a local frame: each new one is put against a random side
    of a random earlier one (flush, offset along the side at random) at the first of
    ``attempts`` tries whose footprint rectangle overlaps nothing; then the whole arrangement is
    rotated by a uniform angle and centred near the workspace centre. Each object's own yaw is a
    random multiple of 90 degrees.
    """
    o = world.num_slots
    k_slot, k_turn, k_try, k_rot, k_shift, k_col = jax.random.split(key, 6)
    active = _choose_slots(k_slot, world, num_objects)
    turn = jax.random.randint(k_turn, (o,), 0, 4)
    size = jnp.asarray(world.size_m[:, :2])
    half = jnp.where((turn % 2 == 1)[:, None], size[:, ::-1], size) / 2  # [O, 2] local half extents
    order = jnp.argsort(jnp.where(active, jax.random.uniform(k_try, (o,)), 2.0))  # active first

    def overlaps(centres, placed, c, h):
        d = jnp.abs(centres - c)
        hit = (d[:, 0] < half[:, 0] + h[0] - 1e-6) & (d[:, 1] < half[:, 1] + h[1] - 1e-6)
        return (hit & placed).any()

    def place(carry, inp):
        centres, placed, n = carry
        i, key = inp
        keys = jax.random.split(key, attempts)

        def candidate(k):
            k1, k2, k3 = jax.random.split(k, 3)
            j = order[jax.random.randint(k1, (), 0, jnp.maximum(n, 1))]
            side = jax.random.randint(k2, (), 0, 4)
            u = jax.random.uniform(k3, (), minval=-1.0, maxval=1.0)
            axis = side % 2
            sign = jnp.where(side < 2, 1.0, -1.0)
            normal = jnp.where(axis == 0, jnp.array([1.0, 0.0]), jnp.array([0.0, 1.0])) * sign
            tangent = jnp.array([1.0, 1.0]) - jnp.abs(normal)
            c = centres[j] + normal * (half[j] + half[i] + gap_m) + tangent * u * (half[j] + half[i]) * 0.8
            return jnp.where(n == 0, jnp.zeros(2), c)

        cands = jax.vmap(candidate)(keys)
        bad = jax.vmap(lambda c: overlaps(centres, placed, c, half[i]))(cands)
        first = jnp.argmin(bad)
        ok = ~bad[first] & active[i]
        centres = centres.at[i].set(jnp.where(ok, cands[first], centres[i]))
        placed = placed.at[i].set(ok)
        return (centres, placed, n + ok.astype(jnp.int32)), None

    init = (jnp.zeros((o, 2)), jnp.zeros(o, bool), jnp.asarray(0))
    (centres, placed, _), _ = jax.lax.scan(place, init, (order, jax.random.split(k_try, o)))
    active = active & placed
    mean = jnp.sum(jnp.where(active[:, None], centres, 0.0), 0) / jnp.maximum(active.sum(), 1)
    theta = jax.random.uniform(k_rot, (), minval=-math.pi, maxval=math.pi)
    rot = jnp.array([[jnp.cos(theta), -jnp.sin(theta)], [jnp.sin(theta), jnp.cos(theta)]])
    shift = jnp.array(geometry.WORKSPACE_CENTRE) + jax.random.uniform(k_shift, (2,), minval=-0.05, maxval=0.05)
    xy = (centres - mean) @ rot.T + shift
    yaw = theta + turn * (math.pi / 2)
    z = jnp.asarray(world.half_height_m) + 5e-4
    pos = jnp.concatenate([xy, z[:, None]], -1)
    return Scene(pos.astype(jnp.float32), geometry.quat_from_yaw(yaw).astype(jnp.float32), active,
                 _random_colours(k_col, o), jnp.asarray(-1, jnp.int32))


@functools.cache
def _footprint_fn(world: World, size: int, pixel_size_m: float):
    """Jitted (only [O] bool, pos [O,3], quat [O,4], colour [O,3]) -> [size, size] bool footprint."""
    from mjx_clutter import render

    return jax.jit(lambda only, pos, quat, colour: render.render_poses(
        world, pos, quat, only, colour, image_size=size, pixel_size_m=pixel_size_m).depth > 0)


def footprint_overlaps_m2(world: World, scene: Scene, pixel_size_m: float = 0.001) -> np.ndarray:
    """[O] area (m^2) where each active slot's top-down footprint overlaps any other slot's.

    Objects side by side on the table do not overlap, so in a loaded benchmark scene a large value
    points at a wrong pose conversion, unless one object rests on another (seen from above, they
    overlap). Each slot is rendered alone on a grid of ``pixel_size_m`` over the workspace; zero
    for inactive slots.
    """
    size = int(round((geometry.X_MAX - geometry.X_MIN) / pixel_size_m))
    active = np.asarray(scene.active)
    draw = _footprint_fn(world, size, pixel_size_m)
    masks = {int(i): np.asarray(draw(jnp.arange(world.num_slots) == i, scene.pos_m, scene.quat, scene.colour))
             for i in np.flatnonzero(active)}
    out = np.zeros(world.num_slots)
    if masks:
        shared = sum(m.astype(np.int32) for m in masks.values()) > 1  # pixels under two or more slots
        for i, m in masks.items():
            out[i] = float((m & shared).sum()) * pixel_size_m ** 2
    return out
