"""One compiled MuJoCo model for every scene: a fixed pool of object slots, a pusher, a gripper.

A pool is a static list of (object, count). Each slot is a free body of one library object; a
scene activates some slots and parks the rest far from everything, floating under an applied
force that cancels gravity, so parked slots never touch anything. Slots of one object type are
interchangeable, so any scene whose per-type counts fit the pool runs on the same compiled
model.

The same MJCF yields two ``MjModel`` variants with identical state layout: ``push_model`` (the
gripper's fingers collide with nothing) and ``grasp_model`` (the pusher collides with nothing),
so a push never pays for gripper contact pairs and vice versa.

The tools are real bodies on joints driven by stiff position servos (not mocap bodies, whose
velocity MuJoCo takes as zero, so friction against them would vanish): the pusher has slide
joints x, y, z; the gripper slide joints x, y, z, a yaw hinge and two finger slides.

State layout (nq = 7 O + 9, nv = 6 O + 9): slot i's free joint is qpos[7i:7i+7] (x, y, z, qw,
qx, qy, qz) and qvel[6i:6i+6]; then pusher (x, y, z), gripper (x, y, z, yaw), fingers (a, b).
Controls (nu = 9) are the servo targets in the same order.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
from typing import TYPE_CHECKING, Literal

import numpy as np

from mjx_clutter import objects as objlib

if TYPE_CHECKING:
    import mujoco

# Collision bits: objects collide with everything; the table, pusher and fingers only with objects.
BIT_OBJECT, BIT_TABLE, BIT_PUSHER, BIT_FINGER = 1, 2, 4, 8

PUSHER_PARK = (-1.0, 0.0, 1.0)
GRIPPER_PARK = (-1.0, 1.0, 1.0)
TOOL_MASS_KG = 0.4
FINGER_OPEN_M = 0.0425  # per finger: inner gap 0.085 m when open
FINGER_THICKNESS_M = 0.01
FINGER_WIDTH_M = 0.022
FINGER_LENGTH_M = 0.06


@dataclasses.dataclass(frozen=True)
class PoolConfig:
    """Which objects the slots hold, as (library name, count) pairs. Static: one compile each."""

    slots: tuple[tuple[str, int], ...]

    @classmethod
    def from_pairs(cls, pairs) -> PoolConfig:
        """A pool from (name, count) pairs as a dataset manifest stores them (JSON lists)."""
        try:
            return cls(tuple((str(n), int(c)) for n, c in pairs))
        except (TypeError, ValueError) as e:
            raise ValueError(f"a pool is a list of [object name, count] pairs; got {pairs!r}") from e

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(n for n, c in self.slots for _ in range(c))

    @property
    def size(self) -> int:
        return sum(c for _, c in self.slots)

    def capacity(self, name: str) -> int:
        return sum(c for n, c in self.slots if n == name)


POOLS: dict[str, PoolConfig] = {
    # Every VFT simple and hard case fits (per-type maxima over the 32 files).
    "vft": PoolConfig(
        (
            ("vft/cube", 4),
            ("vft/rect", 7),
            ("vft/half_cube", 3),
            ("vft/cylinder", 7),
            ("vft/half_cylinder", 1),
            ("vft/triangle", 4),
            ("vft/concave", 3),
        )
    ),
    # Random 10-object VFT clutter (GN data, push data, benchmarks): 2 of each type, 14 slots.
    "vft-10": PoolConfig(tuple((o.name, 2) for o in objlib.VFT_OBJECTS)),
    # DIPN's eight objects, five each: DIPN/VPG hard cases and random 30-object clutter.
    "dipn": PoolConfig(tuple((o.name, 5) for o in objlib.DIPN_OBJECTS)),
    # One of every VFT and DIPN object (15 slots): GN data for planners that meet both sets.
    "mixed": PoolConfig(tuple((o.name, 1) for o in objlib.VFT_OBJECTS + objlib.DIPN_OBJECTS)),
    # Tiny pools for tests and the CPU demo.
    "tiny": PoolConfig((("vft/cube", 2), ("vft/rect", 1), ("vft/cylinder", 1))),
}


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """Simulation settings (see DESIGN.md for why these values)."""

    timestep_s: float = 0.005
    iterations: int = 8  # 4 left the Newton solver unconverged: MJX and C then disagreed by degrees
    ls_iterations: int = 8
    cone: Literal["pyramidal", "elliptic"] = "elliptic"  # isotropic friction: see tests/test_physics.py
    solver: Literal["Newton", "CG"] = "Newton"
    # The MJX backend's solver, when it differs from the C engine's (None = the same). MJX's dense
    # Newton is 71 % of a GPU step; mjx_solver="CG", mjx_iterations=16 is 1.63x faster on one H100
    # but turned one object 4.3 deg off the C engine in tests/test_physics.py's parity cases (CG-32
    # passes them); docs/benchmarks.md.
    mjx_solver: Literal["Newton", "CG"] | None = None
    mjx_iterations: int | None = None
    object_friction: float = 0.5
    table_friction: float = 0.5
    pusher_friction: float = 0.5
    finger_friction: float = 1.0
    object_mass_kg: float = 0.1
    # rolling friction of the table (m; VFT's objects: 0.001): a toppled cylinder rolls to a stop
    # instead of on and off the table (0 = none, the table's contacts then have condim 3)
    rolling_friction_m: float = 0.001
    # MJX backend: contact slots per step in the push model (the most penetrating kept; -1 = all).
    # MJX pays for every slot in the solver; 10-object pushes use at most about 60, and 64 gave
    # 1.35x on the CPU at the same outcomes (docs/benchmarks.md)
    max_contact_points: int = 64
    # the same for the grasp model: the jaws add contacts, and 64 moved objects by up to 25 mm there
    grasp_max_contact_points: int = 96
    max_geom_pairs: int = 48  # candidate pairs per geom-type pair after distance culling; -1 = all
    # MJX backend broad phase (mjx_clutter.collision): at most this many partners per geom in each
    # collision group, ranked by oriented-box separation; 0 = MJX's own (max_geom_pairs) only
    broadphase_neighbours: int = 6
    pusher_radius_m: float = 0.01
    finger_force_n: float = 15.0
    finger_kp: float = 400.0
    tool_kp: float = 4000.0  # pusher / gripper position servos (N/m), tool mass TOOL_MASS_KG
    tool_kv: float = 80.0  # (N s/m)
    tool_press_n: float = 10.0  # the pusher presses down with at most this force
    tool_kp_yaw: float = 20.0  # (N m/rad)
    tool_kv_yaw: float = 0.5


def park_position(slot: int) -> np.ndarray:
    """Where an inactive slot floats: a grid 1.5 m away from the workspace, 0.3 m apart."""
    return np.array([1.5 + 0.3 * (slot % 8), 1.5 + 0.3 * (slot // 8), 0.5])


def _fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(v))


def build_mjcf(pool: PoolConfig, physics: PhysicsConfig, variant: Literal["push", "grasp"]) -> str:
    """The MJCF text of a pool. ``variant`` picks which tool can touch objects."""
    assets, bodies = [], []
    obj_aff = BIT_OBJECT | BIT_PUSHER | BIT_FINGER
    mesh_done = set()
    for slot, name in enumerate(pool.names):
        spec = objlib.get(name)
        total_volume = sum(p.volume() for p in spec.pieces)
        geoms = []
        for k, piece in enumerate(spec.pieces):
            mass = physics.object_mass_kg * piece.volume() / total_volume
            common = (
                f'contype="{BIT_OBJECT}" conaffinity="{obj_aff}" mass="{mass:.9g}" '
                f'friction="{physics.object_friction} 1e-5 1e-5"'
            )
            if piece.is_box:
                geoms.append(
                    f'<geom type="box" size="{_fmt(piece.box_half_sizes())}" '
                    f'pos="{_fmt(piece.box_centre())}" {common}/>'
                )
            else:
                mesh = f"{name.replace('/', '_')}_{k}"
                if mesh not in mesh_done:
                    assets.append(f'<mesh name="{mesh}" vertex="{_fmt(piece.vertices())}"/>')
                    mesh_done.add(mesh)
                geoms.append(f'<geom type="mesh" mesh="{mesh}" {common}/>')
        bodies.append(
            f'<body name="slot{slot}" pos="{_fmt(park_position(slot))}">'
            f'<freejoint name="slot{slot}"/>{"".join(geoms)}</body>'
        )

    on = lambda bit: f'contype="{bit}" conaffinity="{BIT_OBJECT}"'
    off = 'contype="0" conaffinity="0"'
    pusher_bits = on(BIT_PUSHER) if variant == "push" else off
    finger_bits = on(BIT_FINGER) if variant == "grasp" else off
    r = physics.pusher_radius_m
    t, w, ln = FINGER_THICKNESS_M, FINGER_WIDTH_M, FINGER_LENGTH_M
    kp, kv = physics.tool_kp, physics.tool_kv
    slide = lambda name, axis: f'<joint name="{name}" type="slide" axis="{axis}"/>'
    finger = lambda side, sign: (
        f'<body name="finger_{side}"><joint name="finger_{side}" type="slide" axis="{sign} 0 0" '
        f'range="0 {FINGER_OPEN_M}" damping="2" armature="0.01"/>'
        f'<geom type="box" size="{t / 2} {w / 2} {ln / 2}" pos="{sign * t / 2} 0 {ln / 2}" mass="0.02" '
        f'friction="{physics.finger_friction} 0.005 0.0001" {finger_bits}/></body>'
    )
    servo = lambda joint, gain, damp: f'<position joint="{joint}" kp="{gain}" kv="{damp}"/>'
    numerics = []
    contacts = physics.max_contact_points if variant == "push" else physics.grasp_max_contact_points
    if contacts > 0:
        numerics.append(f'<numeric name="max_contact_points" data="{contacts}"/>')
    if physics.max_geom_pairs > 0:
        numerics.append(f'<numeric name="max_geom_pairs" data="{physics.max_geom_pairs}"/>')
    return f"""<mujoco model="mjx_clutter_{variant}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{physics.timestep_s}" integrator="Euler" cone="{physics.cone}" solver="{physics.solver}"
          iterations="{physics.iterations}" ls_iterations="{physics.ls_iterations}">
    <flag eulerdamp="disable"/>
  </option>
  <custom>{"".join(numerics)}</custom>
  <default><geom condim="3" solref="0.01 1" solimp="0.95 0.99 0.001"/></default>
  <asset>{"".join(assets)}</asset>
  <worldbody>
    <geom name="table" type="plane" size="0 0 0.05" contype="{BIT_TABLE}" conaffinity="{BIT_OBJECT}"
          friction="{physics.table_friction} 1e-5 {max(physics.rolling_friction_m, 1e-5)}"
          condim="{6 if physics.rolling_friction_m > 0 else 3}"/>
    {"".join(bodies)}
    <body name="pusher" gravcomp="1">
      {slide("pusher_x", "1 0 0")}{slide("pusher_y", "0 1 0")}{slide("pusher_z", "0 0 1")}
      <geom type="capsule" fromto="0 0 {r} 0 0 0.08" size="{r}" mass="{TOOL_MASS_KG}"
            friction="{physics.pusher_friction} 0.005 0.0001" {pusher_bits}/>
    </body>
    <body name="gripper" gravcomp="1">
      {slide("gripper_x", "1 0 0")}{slide("gripper_y", "0 1 0")}{slide("gripper_z", "0 0 1")}
      <joint name="gripper_yaw" type="hinge" axis="0 0 1" armature="0.01"/>
      <geom type="box" size="0.01 0.01 0.01" pos="0 0 {ln + 0.01}" mass="{TOOL_MASS_KG}" {off}/>
      {finger("a", 1)}{finger("b", -1)}
    </body>
  </worldbody>
  <actuator>
    {servo("pusher_x", kp, kv)}{servo("pusher_y", kp, kv)}
    <position joint="pusher_z" kp="{kp}" kv="{kv}" forcerange="-{physics.tool_press_n} {physics.tool_press_n}"/>
    {servo("gripper_x", kp, kv)}{servo("gripper_y", kp, kv)}{servo("gripper_z", kp, kv)}
    {servo("gripper_yaw", physics.tool_kp_yaw, physics.tool_kv_yaw)}
    <position joint="finger_a" kp="{physics.finger_kp}" ctrlrange="0 {FINGER_OPEN_M}"
              forcerange="-{physics.finger_force_n} {physics.finger_force_n}"/>
    <position joint="finger_b" kp="{physics.finger_kp}" ctrlrange="0 {FINGER_OPEN_M}"
              forcerange="-{physics.finger_force_n} {physics.finger_force_n}"/>
  </actuator>
</mujoco>"""


class World:
    """A pool compiled once: the MuJoCo models and per-slot constants.

    Immutable after construction, hashed by identity, so it can be a static argument of
    ``jax.jit``. Build it with :func:`make_world` (cached per configuration).
    """

    def __init__(self, pool: PoolConfig, physics: PhysicsConfig):
        self.pool = pool
        self.physics = physics
        self.num_slots = pool.size
        self.slot_names = pool.names
        o = self.num_slots
        specs = [objlib.get(n) for n in self.slot_names]
        self.slot_type = np.array([[s.name for s in objlib.LIBRARY.values()].index(n) for n in self.slot_names])
        self.half_height_m = np.array([s.half_height_m for s in specs], np.float32)
        self.size_m = np.array([s.size_m for s in specs], np.float32)
        self.park_pos = np.stack([park_position(i) for i in range(o)]).astype(np.float32)
        self.tool_qpos_adr = 7 * o  # pusher xyz, gripper xyz yaw, fingers a b
        self.tool_qvel_adr = 6 * o
        self._mjx = {}
        self._caps = {}

    # The MuJoCo models are compiled on first use: rendering, reading and training on datasets
    # need only the slot constants above, and no MuJoCo at all.
    def _compile(self, variant: Literal["push", "grasp"]) -> mujoco.MjModel:
        import mujoco

        m = mujoco.MjModel.from_xml_string(build_mjcf(self.pool, self.physics, variant))
        o = self.num_slots
        assert m.nq == 7 * o + 9 and m.nv == 6 * o + 9 and m.nu == 9, (m.nq, m.nv, m.nu)
        return m

    @functools.cached_property
    def push_model(self) -> mujoco.MjModel:
        """The variant whose fingers collide with nothing."""
        return self._compile("push")

    @functools.cached_property
    def grasp_model(self) -> mujoco.MjModel:
        """The variant whose pusher collides with nothing."""
        return self._compile("grasp")

    @functools.cached_property
    def slot_mass(self) -> np.ndarray:
        """[O] float32 mass of each slot's body subtree (kg)."""
        m = self.push_model
        return np.array([m.body_subtreemass[m.body(f"slot{i}").id] for i in range(self.num_slots)], np.float32)

    @functools.cached_property
    def gravity(self) -> float:
        """Gravity's magnitude (m/s^2)."""
        return float(-self.push_model.opt.gravity[2])

    def mjx_model(self, variant: Literal["push", "grasp"]):
        """The MJX (JAX backend) model of a variant, put on the default device once, with the
        MJX solver settings (``mjx_solver``, ``mjx_iterations``) in place of the C engine's."""
        if variant not in self._mjx:
            import jax
            import mujoco

            from mjx_clutter._mjx import mjx

            m = copy.copy(self.model(variant))
            if self.physics.mjx_solver is not None:
                m.opt.solver = getattr(mujoco.mjtSolver, f"mjSOL_{self.physics.mjx_solver.upper()}")
            if self.physics.mjx_iterations is not None:
                m.opt.iterations = self.physics.mjx_iterations
            with jax.ensure_compile_time_eval():  # safe to call first from inside a trace
                self._mjx[variant] = mjx.put_model(m)
        return self._mjx[variant]

    def pair_caps(self, variant: Literal["push", "grasp"]):
        """Per-collision-group pair caps of the MJX broad phase, or None for MJX's own."""
        if self.physics.broadphase_neighbours <= 0:
            return None
        if variant not in self._caps:
            from mjx_clutter import collision

            self._caps[variant] = collision.group_caps(self.model(variant), self.physics.broadphase_neighbours)
        return self._caps[variant]

    def model(self, variant: Literal["push", "grasp"]) -> mujoco.MjModel:
        return self.push_model if variant == "push" else self.grasp_model

    def __repr__(self) -> str:
        return f"World({self.num_slots} slots, nv={6 * self.num_slots + 9}, {self.physics.cone} cone)"


@functools.cache
def make_world(pool: str | PoolConfig = "vft", physics: PhysicsConfig = PhysicsConfig()) -> World:
    """The world of a named (``POOLS``) or explicit pool; one instance per configuration."""
    if isinstance(pool, str):
        if pool not in POOLS:
            raise KeyError(f"unknown pool {pool!r}; known pools: {', '.join(POOLS)}")
        pool = POOLS[pool]
    return World(pool, physics)


#: PhysicsConfig fields whose default is not what things were made with before they existed: a saved
#: config that lacks one was made with the value here (primitives.LEGACY_VALUES carries it on)
PHYSICS_LEGACY_VALUES = {"rolling_friction_m": 0.0}


def dataset_world(manifest: dict) -> World:
    """The world a dataset was made in: its named pool (or the manifest's pool list) and its physics
    (a field the manifest lacks at the value things were made with before it existed).

    Imports no MuJoCo: rendering a dataset's states again (``dataset_images restore``, ``view_data``)
    needs only the pool's geometry, and the simulator's models compile on first use.
    """
    cfg = manifest["config"]
    pool = POOLS.get(cfg.get("pool", "")) or PoolConfig.from_pairs(manifest["pool"])
    return make_world(pool, PhysicsConfig(**{**PHYSICS_LEGACY_VALUES, **cfg.get("physics", {})}))
