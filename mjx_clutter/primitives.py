"""Push and grasp primitives as open-loop control schedules, shared by both physics backends.

A primitive is a teleport of the tools (joint positions set between phases) followed by a
schedule: for every simulation step the targets of the nine tool servos (``ctrl`` [9]: pusher
x, y, z; gripper x, y, z, yaw; fingers a, b). The applied generalised force that floats the
parked slots (``qfrc_applied`` [nv]) is constant within a phase. The MJX
backend (``mjx_clutter.sim``) evaluates the schedule step by step inside ``lax.scan``; the C
backend (``mjx_clutter.sim_cpu``) materialises it as arrays for ``mujoco.rollout``. Same
numbers, same physics.

Push: the pusher is lowered onto the start point to height ``z_m`` (its z servo is force-limited,
so it rests on an object it lands on), travels ``length_m`` along the push direction at
``push_speed_m_s``, holds at the end, and is then lifted away while the scene
settles. Grasp: the gripper, rotated so its jaws close along ``angle_rad``, descends open from
``approach_height_m`` above the grasp height, closes, lifts, holds; success is decided from the
lifted objects' heights, the grasped slot is removed and the rest settles.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from mjx_clutter.types import GraspAction, PushAction
from mjx_clutter.world import FINGER_OPEN_M, GRIPPER_PARK, PHYSICS_LEGACY_VALUES, PUSHER_PARK, World

GRASP_REMOVALS = ("lifted", "highest")
# Settings whose default is not what things were made with before they existed: a saved config
# (dataset manifest, results.json) that lacks one was made with the value here. PrimitiveConfig's
# fields, and the physics ones both as evaluate.py has them (top level) and as datagen does (nested)
LEGACY_VALUES = {"grasp_close_ramp_steps": 0, "settle_max_steps": 60, **PHYSICS_LEGACY_VALUES,
                 "physics": PHYSICS_LEGACY_VALUES}


@dataclasses.dataclass(frozen=True)
class PrimitiveConfig:
    """Static timing of the primitives (step counts are derived from it and change the compile)."""

    push_speed_m_s: float = 0.1
    push_descend_steps: int = 10  # the pusher is lowered onto the start point from 3 cm above
    push_descend_m: float = 0.03
    max_push_length_m: float = 0.074  # VFT; the DIPN preset uses 0.10
    settle_max_steps: int = 200  # after a push or grasp, at most this many steps (1 s; 60 before 2026-12-24) ...
    settle_chunk_steps: int = 10  # ... checked every chunk; stop once all active objects are slower than
    settle_speed_m_s: float = 5e-3  # VFT's "static" threshold
    grasp_approach_height_m: float = 0.08
    grasp_descend_steps: int = 32
    grasp_close_steps: int = 50
    # the finger targets move from open to shut over this many of the close steps (20: the fingers
    # close at up to about 0.6 m/s, DIPN's RG2 at 0.5; 0 = at once, as before 2026-12-24: they slam
    # shut at up to 3.7 m/s, bounce, and the jolt can flick the grasped object's neighbours off the table)
    grasp_close_ramp_steps: int = 20
    grasp_lift_steps: int = 40
    grasp_hold_steps: int = 20
    grasp_lift_m: float = 0.10
    grasp_success_lift_m: float = 0.04  # an object counts as grasped if raised this far
    # which object a successful grasp takes off the table: "lifted" = the one raised most (the
    # gripper carries it away); "highest" = the highest of those raised, as DIPN's and VPG's
    # simulations do (they teleport the highest object, dipn:robot.py:638-661): an object riding
    # on the grasped one is taken and the grasped one falls back. The others settle, gripper gone.
    grasp_removal: str = "lifted"
    blowup_speed_m_s: float = 5.0  # any active object faster than this => physics went bad

    def __post_init__(self):
        if self.grasp_removal not in GRASP_REMOVALS:
            raise ValueError(f"grasp_removal {self.grasp_removal!r}: expected one of {', '.join(GRASP_REMOVALS)}")
        if not 0 <= self.grasp_close_ramp_steps <= self.grasp_close_steps:
            raise ValueError(f"grasp_close_ramp_steps must lie in [0, grasp_close_steps = {self.grasp_close_steps}], "
                             f"got {self.grasp_close_ramp_steps}")

    def push_steps(self, timestep_s: float) -> int:
        travel = int(math.ceil(self.max_push_length_m / (self.push_speed_m_s * timestep_s) - 1e-9))
        return self.push_descend_steps + travel

    def grasp_steps(self) -> int:
        return self.grasp_descend_steps + self.grasp_close_steps + self.grasp_lift_steps + self.grasp_hold_steps


def antigravity(world: World, active) -> jnp.ndarray:
    """[nv] applied force that floats every inactive slot (cancels its weight exactly)."""
    o = world.num_slots
    fz = jnp.where(active, 0.0, jnp.asarray(world.slot_mass) * world.gravity)
    slot = jnp.zeros((o, 6)).at[:, 2].set(fz).reshape(-1)
    return jnp.concatenate([slot, jnp.zeros(9)])


_PUSHER_PARK = np.array(PUSHER_PARK, np.float32)  # numpy: importing must not start a JAX backend
_GRIPPER_PARK = np.array(GRIPPER_PARK + (0.0,), np.float32)  # x, y, z, yaw
_OPEN = np.full((2,), FINGER_OPEN_M, np.float32)


def tools_at(world: World, qpos, qvel, pusher=None, gripper=None, pusher_vel=None):
    """Teleport the tools: set their joint positions (parked where not given) and velocities.

    pusher: [3] (x, y, z) of the pusher's bottom; gripper: [4] (x, y, z, yaw) of the finger tips.
    The fingers are set open and at rest.
    """
    a, v = world.tool_qpos_adr, world.tool_qvel_adr
    p = _PUSHER_PARK if pusher is None else pusher
    g = _GRIPPER_PARK if gripper is None else gripper
    pv = jnp.zeros(3) if pusher_vel is None else pusher_vel
    qpos = qpos.at[a : a + 9].set(jnp.concatenate([p, g, _OPEN]))
    qvel = qvel.at[v : v + 9].set(jnp.concatenate([pv, jnp.zeros(6)]))
    return qpos, qvel


def _ctrl(world: World, pusher=None, gripper=None, fingers=None):
    p = _PUSHER_PARK if pusher is None else pusher
    g = _GRIPPER_PARK if gripper is None else gripper
    f = _OPEN if fingers is None else fingers
    return jnp.concatenate([p, g, f])


def _lead(world: World) -> float:
    """Seconds a position servo lags a ramp (kv / kp): targets are moved that far ahead."""
    return world.physics.tool_kv / world.physics.tool_kp


def push_start(world: World, cfg: PrimitiveConfig, qpos, qvel, action: PushAction):
    """Tools placed for a push: the pusher above the start point (it is lowered, not dropped in,
    so a start on top of an object lands on it instead of teleporting into it)."""
    start = jnp.concatenate([action.start_xy_m, (action.z_m + cfg.push_descend_m)[None]])
    return tools_at(world, qpos, qvel, pusher=start)


def push_schedule(world: World, cfg: PrimitiveConfig, action: PushAction, t):
    """Servo targets [9] at push step ``t`` (int, may be traced): lower, then travel."""
    dt = world.physics.timestep_s
    nd = cfg.push_descend_steps
    t = jnp.asarray(t, jnp.float32)
    lower = jnp.clip((t + 1.0 + _lead(world) / dt) / nd, 0.0, 1.0)
    z = action.z_m + cfg.push_descend_m * (1.0 - lower)
    travel = cfg.push_speed_m_s * dt * jnp.maximum(t + 1.0 - nd, 0.0)
    moving = (travel < action.length_m) & (t >= nd - 1)
    travel = jnp.minimum(travel + jnp.where(moving, cfg.push_speed_m_s * _lead(world), 0.0), action.length_m)
    xy = action.start_xy_m + travel * action.direction
    return _ctrl(world, pusher=jnp.concatenate([xy, z[None]]))


def idle_schedule(world: World):
    """Servo targets [9] while settling: both tools parked, fingers open."""
    return _ctrl(world)


def grasp_start(world: World, cfg: PrimitiveConfig, qpos, qvel, action: GraspAction):
    """Tools placed for a grasp: the open gripper above the grasp point, rotated."""
    g = jnp.concatenate([action.xy_m, (action.z_m + cfg.grasp_approach_height_m)[None], action.angle_rad[None]])
    return tools_at(world, qpos, qvel, gripper=g)


def grasp_schedule(world: World, cfg: PrimitiveConfig, action: GraspAction, t):
    """Servo targets [9] at grasp step ``t``: descend open, close, lift, hold."""
    nd, nc, nl = cfg.grasp_descend_steps, cfg.grasp_close_steps, cfg.grasp_lift_steps
    dt = world.physics.timestep_s
    t = jnp.asarray(t, jnp.float32)
    top = cfg.grasp_approach_height_m
    lead = _lead(world) / dt  # in steps
    down = jnp.clip((t + 1.0 + lead) / nd, 0.0, 1.0)
    up = jnp.clip((t - nd - nc + 1.0 + lead) / nl, 0.0, 1.0)
    z = action.z_m + top * (1.0 - down) + cfg.grasp_lift_m * up
    shut = jnp.clip((t - nd + 1.0) / max(cfg.grasp_close_ramp_steps, 1), 0.0, 1.0)  # 0 or 1: shut at step nd
    fingers = FINGER_OPEN_M * (1.0 - shut) * jnp.ones(2)
    gripper = jnp.concatenate([action.xy_m, z[None], action.angle_rad[None]])
    return _ctrl(world, gripper=gripper, fingers=fingers)


def grasp_result(world: World, cfg: PrimitiveConfig, slot_z, active, z_before):
    """Which slot a grasp takes off the table after the lift (``cfg.grasp_removal``).

    slot_z, z_before: [O] body-centre heights after the lift and before the grasp.
    Returns (success [] bool: some object was raised ``grasp_success_lift_m``, slot [] int32, -1
    when none): the slot raised most ("lifted") or the highest raised one ("highest").
    """
    raised = jnp.where(active, slot_z - z_before, -jnp.inf)
    lifted = raised > cfg.grasp_success_lift_m
    if cfg.grasp_removal == "highest":
        slot = jnp.argmax(jnp.where(lifted, slot_z, -jnp.inf))
    else:
        slot = jnp.argmax(raised)
    success = lifted.any()
    return success, jnp.where(success, slot, -1).astype(jnp.int32)


def physics_ok(world: World, cfg: PrimitiveConfig, qpos, qvel, active):
    """[] bool: finite, no blow-up, no active object through the table."""
    o = world.num_slots
    finite = jnp.isfinite(qpos).all() & jnp.isfinite(qvel).all()
    q = qpos[: 7 * o].reshape(o, 7)
    v = qvel[: 6 * o].reshape(o, 6)
    speed = jnp.linalg.norm(v[:, :3], axis=-1)
    fast = jnp.where(active, speed > cfg.blowup_speed_m_s, False).any()
    sunk = jnp.where(active, q[:, 2] < -0.005, False).any()
    return finite & ~fast & ~sunk


def max_active_speed(world: World, qvel, active):
    o = world.num_slots
    v = qvel[: 6 * o].reshape(o, 6)
    return jnp.max(jnp.where(active, jnp.linalg.norm(v[:, :3], axis=-1), 0.0))


def grasp_depth_m(surface_height_m, offset_m: float = 0.04, floor_m: float = 0.005):
    """Finger-tip height for a grasp at a pixel of height ``surface_height_m``: surface - 4 cm."""
    return jnp.maximum(surface_height_m - offset_m, floor_m)
