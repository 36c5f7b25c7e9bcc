"""Large-scale data generation: push samples (DIPN) and grasp samples (GN), sharded, resumable.

    python -m mjx_clutter.datagen push  --num-samples 1000000 --out data/push
    python -m mjx_clutter.datagen grasp --num-samples 20000   --out data/grasp

Every field of :class:`PushGenConfig` / :class:`GraspGenConfig` is a command-line override.

Determinism: sample ``i`` of batch ``b`` is made from ``fold_in(key(seed), b)`` split ``batch``
ways, whatever the number of devices, so the same seed gives byte-identical shards on 1 or N
devices. Kept samples fill shards of ``shard_size`` in order.

Multi-host launch (one command per host, or several processes on one machine)::

    python -m mjx_clutter.datagen push --out data/push --num-samples 1000000 \
        --coordinator host0:12345 --num-processes 2 --process-id 0     # on host 0
    python -m mjx_clutter.datagen push --out data/push --num-samples 1000000 \
        --coordinator host0:12345 --num-processes 2 --process-id 1     # on host 1
    python -m mjx_clutter.datagen merge data/push                     # one manifest over proc-*
 Resume: the manifest records the
batch and position where the next shard starts, and the drop counts of the batches consumed
before it; rerunning the same command regenerates from there, so a SIGKILL at any moment loses
and duplicates nothing. Multi-host: each ``jax.distributed`` process writes its own
``proc-NNNNN`` folder (batches b = p, p + P, ...) and :func:`merge_manifests` joins them.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from collections.abc import Callable
from typing import Literal, Union

import jax
import jax.numpy as jnp
import numpy as np
import tyro
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm import tqdm

from mjx_clutter import dataset as ds
from mjx_clutter import distributed, geometry, render, scenes, sim
from mjx_clutter.compile_cache import enable_compile_cache
from mjx_clutter.config_diff import resume_differences
from mjx_clutter.dataset_images import RESTORED_KEY, STRIPPED_KEY
from mjx_clutter.primitives import LEGACY_VALUES, PrimitiveConfig
from mjx_clutter.push_candidates import sample_push_candidates, vft_config
from mjx_clutter.sim_cpu import CpuBackend
from mjx_clutter.state import SimState, scene_to_state
from mjx_clutter.types import GraspAction, PushAction, tree_where
from mjx_clutter.world import POOLS, PhysicsConfig, World, make_world

# Why a push sample was dropped (0 = kept).
PUSH_DROP_REASONS = ("kept", "physics", "toppled_before", "toppled_after", "left_workspace", "no_candidate")
GRASP_DROP_REASONS = ("kept", "physics")
# VFT's object-count distribution for random drops (1..9 objects).
VFT_RANDOM_COUNT_P = (0.01, 0.04, 0.05, 0.15, 0.2, 0.2, 0.15, 0.1, 0.1)


@dataclasses.dataclass(frozen=True)
class GenConfig:
    """What every generator shares: output, size, seed, pool, batching, engine, devices, hosts."""

    out: str = "data/out"
    num_samples: int = 1000
    seed: int = 0
    pool: str = "vft-10"
    batch: int = 64  # samples simulated together (split over devices)
    shard_size: int = 1024
    engine: Literal["mjx", "cpu"] = "mjx"
    progress: bool = True
    devices: int = 0  # local devices to split each batch over; 0 = all (the data does not depend on it)
    coordinator: str = ""  # multi-host: host:port of process 0 (jax.distributed); empty = single process
    num_processes: int = 1
    process_id: int = 0
    physics: PhysicsConfig = PhysicsConfig()  # e.g. --physics.mjx-solver CG --physics.mjx-iterations 16
    # after each push or grasp the scene settles for at most this many physics steps, until every object
    # is slower than 5 mm/s (PrimitiveConfig.settle_max_steps); 60 in every dataset made before this field
    settle_max_steps: int = PrimitiveConfig.settle_max_steps


@dataclasses.dataclass(frozen=True)
class PushGenConfig(GenConfig):
    """Push (DIPN) data: VFT's mix of random drops and packed scenes, pushes as the planners sample them."""

    out: str = "data/push"
    random_scene_share: float = 0.2  # the rest are packed scenes
    packed_min_objects: int = 3
    packed_max_objects: int = 9
    random_push_share: float = 0.1  # pushes from a uniform start/angle instead of the candidates
    num_candidates: int = 64
    push_length_m: float = 0.074
    push_speed_m_s: float = 0.1
    toppled_tilt_rad: float = 0.1
    # Pushes made from each settled scene (each its own candidate, from the same start): settling a
    # drop costs 400 steps against the push's ~200, so 4 per scene roughly halves the steps per
    # sample. Samples i*n .. i*n + n - 1 of a batch then share their start scene.
    pushes_per_scene: int = 1


@dataclasses.dataclass(frozen=True)
class GraspGenConfig(GenConfig):
    """Grasp (GN) data: random drops of up to 10 objects (and, with --packed-share, packed scenes),
    grasps at object pixels and elsewhere, optionally a share picked by a trained GN."""

    out: str = "data/grasp"
    shard_size: int = 512
    min_objects: int = 1
    max_objects: int = 10
    random_orientation: bool = True
    on_object_share: float = 0.8  # grasp pixels drawn on objects; the rest anywhere
    packed_share: float = 0.0  # share of scenes packed edge to edge (the push data's packed scenes)
    packed_min_objects: int = 3
    packed_max_objects: int = 9
    # On-policy grasps (the originals collect GN data with the GN itself): a share of the grasps is
    # picked from a trained GN's Q map, so the data holds the grasps a planner would make, where an
    # overconfident map fails. policy_gn: a nets.checkpoint folder or shipped name ("" = off).
    policy_gn: str = ""
    policy_share: float = 0.5  # of all grasps, picked by policy_gn; the rest as above
    policy_greedy_share: float = 0.5  # of those, the map's argmax; the rest VFT's rank exploration
    policy_q_min: float = 0.2  # VFT: explore among grasps with Q above this ...
    policy_power: float = 1.5  # ... by rank, rank fraction ~ power distribution (np.random.power)
    # Grasps tried on each settled scene (independent attempts from the same start, each its own
    # pixel and angle): the drop's 400-step settle is paid once per N samples. Samples i*n ..
    # i*n + n - 1 of a batch then share their scene.
    grasps_per_scene: int = 1
    # the fingers shut over this many physics steps (PrimitiveConfig.grasp_close_ramp_steps); 0 = at
    # once, as every grasp dataset made before this field existed was (primitives.LEGACY_VALUES)
    grasp_close_ramp_steps: int = PrimitiveConfig.grasp_close_ramp_steps


def _tilt(state: SimState):
    return geometry.tilt_from_quat(state.slot_qpos()[:, 3:7])


def make_push_scene(world: World, cfg: PushGenConfig, key) -> SimState:
    k_kind, k_n, k_r, k_p, k_n2 = jax.random.split(key, 5)
    n_rand = 1 + jax.random.categorical(k_n, jnp.log(jnp.asarray(VFT_RANDOM_COUNT_P)))
    n_pack = jax.random.randint(k_n2, (), cfg.packed_min_objects, cfg.packed_max_objects + 1)
    rnd = scenes.random_drop_scene(k_r, world, jnp.minimum(n_rand, world.num_slots))
    pck = scenes.packed_scene(k_p, world, jnp.minimum(n_pack, world.num_slots))
    is_random = jax.random.uniform(k_kind) < cfg.random_scene_share
    return scene_to_state(world, tree_where(is_random, rnd, pck)), is_random


def choose_push(cfg: PushGenConfig, key, obs, state: SimState):
    """A push among the planner's candidates (uniform over valid ones), or a random one."""
    k_c, k_pick, k_share, k_xy, k_ang = jax.random.split(key, 5)
    cand_cfg = vft_config(push_length_m=cfg.push_length_m)
    pushes, valid, _ = sample_push_candidates(k_c, obs, state.active, cfg.num_candidates, cand_cfg)
    i = jax.random.categorical(k_pick, jnp.where(valid, 0.0, -jnp.inf))
    chosen = jax.tree.map(lambda x: x[i], pushes)
    lo = jnp.array([geometry.X_MIN + 0.05, geometry.Y_MIN + 0.05])
    hi = jnp.array([geometry.X_MAX - 0.05, geometry.Y_MAX - 0.05])
    rand = PushAction.make(jax.random.uniform(k_xy, (2,), minval=lo, maxval=hi),
                           jax.random.uniform(k_ang, (), minval=-math.pi, maxval=math.pi), cfg.push_length_m)
    use_random = jax.random.uniform(k_share) < cfg.random_push_share
    return tree_where(use_random, rand, chosen), use_random, valid.any()


def push_fields(world, cfg, before: SimState, after: SimState, action: PushAction, is_random_scene, random_push,
                has_candidate):
    """Per-sample arrays to store, and the drop reason code."""
    tilt_b, tilt_a = _tilt(before), _tilt(after)
    act = before.active
    toppled_before = jnp.where(act, tilt_b > cfg.toppled_tilt_rad, False).any()
    toppled_after = jnp.where(act, tilt_a > cfg.toppled_tilt_rad, False).any()
    left = jnp.where(act, ~geometry.in_workspace(after.poses()[:, :2]), False).any()
    reason = jnp.select(
        [~after.ok, toppled_before, toppled_after, left, ~has_candidate & ~random_push],
        [1, 2, 3, 4, 5],
        0,
    ).astype(jnp.int8)
    q = before.slot_qpos()
    fields = dict(
        qpos_before=q,  # [O, 7] exact pre-push configuration (re-render with render.render_poses)
        pose_before=before.poses(),
        pose_after=after.poses(),
        active=act,
        colour=before.colour,
        push_start_xy_m=action.start_xy_m,
        push_angle_rad=action.angle_rad,
        push_length_m=action.length_m,
        push_z_m=action.z_m,
        random_push=random_push,
        random_scene=is_random_scene,
    )
    return fields, reason


# How a grasp sample's pixel and rotation were picked (field ``policy``).
GRASP_POLICIES = ("random", "gn_greedy", "gn_explore")


def policy_pick(cfg: GraspGenConfig, key, q_map: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(is_greedy [] bool, flat index into q_map [R*H*W]) of a GN-picked grasp.

    Greedy: the argmax. Explore (VFT's grasp exploration): among the n grasps with Q above
    ``policy_q_min``, ranked by Q ascending, the one at rank floor(u * n) with u ~ power(b),
    density b u^(b-1) (``np.random.power``), so higher Q is likelier; the argmax when n = 0.
    """
    k_g, k_u = jax.random.split(key)
    q = q_map.reshape(-1)
    greedy = jax.random.uniform(k_g) < cfg.policy_greedy_share
    order = jnp.argsort(q)  # ascending
    n = jnp.sum(q > cfg.policy_q_min)
    u = jax.random.uniform(k_u) ** (1.0 / cfg.policy_power)
    rank = q.shape[0] - n + jnp.minimum(jnp.floor(u * n).astype(jnp.int32), n - 1)
    explore = order[jnp.clip(rank, 0, q.shape[0] - 1)]
    top = order[-1]
    return greedy | (n == 0), jnp.where(greedy | (n == 0), top, explore)


def grasp_fields(world, cfg: GraspGenConfig, key, state: SimState, q_map_fn: Callable | None = None):
    """Grasp action for a settled state, plus the observation to store.

    q_map_fn: observation -> [16, H, W] GN Q map; given, ``cfg.policy_share`` of the grasps are
    picked from it (``policy_pick``) and the fields add ``policy`` (index into GRASP_POLICIES),
    ``gn_q`` (the map at the executed grasp) and ``gn_q_max``.
    """
    obs = render.observe(world, state)
    k_on, k_pix, k_any, k_rot = jax.random.split(key, 4)
    on_obj = (obs.seg > 0).reshape(-1)
    pick_on = jax.random.categorical(k_pix, jnp.where(on_obj, 0.0, -jnp.inf))
    pick_any = jax.random.randint(k_any, (), 0, on_obj.shape[0])
    use_on = (jax.random.uniform(k_on) < cfg.on_object_share) & on_obj.any()
    flat = jnp.where(use_on, pick_on, pick_any)
    rot = jax.random.randint(k_rot, (), 0, 16)
    extra = {}
    if q_map_fn is not None:
        q_map = q_map_fn(obs)  # [R, H, W]
        hw = q_map.shape[1] * q_map.shape[2]
        k_use, k_pol = jax.random.split(jax.random.fold_in(key, 1))  # drop-only data keeps its samples
        greedy, pol = policy_pick(cfg, k_pol, q_map)
        use = jax.random.uniform(k_use) < cfg.policy_share
        rot = jnp.where(use, pol // hw, rot)
        flat = jnp.where(use, pol % hw, flat)
        q_flat = q_map.reshape(-1)
        extra = dict(policy=jnp.where(use, jnp.where(greedy, 1, 2), 0).astype(jnp.int8),
                     gn_q=q_flat[rot * hw + flat], gn_q_max=q_flat.max())
    rc = jnp.stack([flat // geometry.IMAGE_SIZE, flat % geometry.IMAGE_SIZE])
    z = jnp.maximum(obs.depth.reshape(-1)[flat] - 0.04, 0.005)
    action = GraspAction.make(geometry.pixel_to_world(rc), rot * math.pi / 8, z)
    fields = dict(
        depth=obs.depth.astype(jnp.float16),
        seg=obs.seg.astype(jnp.uint8),
        colour=state.colour,
        qpos_before=state.slot_qpos(),
        active=state.active,
        grasp_pixel=rc.astype(jnp.int16),
        grasp_rotation=rot.astype(jnp.int8),
        grasp_z_m=z,
        **extra,
    )
    return action, fields


def _policy_q_map_fn(cfg: GraspGenConfig) -> tuple[Callable | None, object]:
    """(q_map_fn(params, obs), params) of ``cfg.policy_gn``, or (None, None) when it is off."""
    if not cfg.policy_gn:
        return None, None
    from nets.gn import GNConfig, grasp_q_map  # lazy: the world package does not need nets
    from nets.score import load

    params, net_cfg = load(cfg.policy_gn)
    if not isinstance(net_cfg, GNConfig):
        raise ValueError(f"--policy-gn {cfg.policy_gn!r} is not a GN checkpoint")
    if net_cfg.num_rotations != 16:
        raise ValueError(f"--policy-gn {cfg.policy_gn!r} has {net_cfg.num_rotations} rotations; grasps use 16")
    return (lambda p, obs: grasp_q_map(p, obs, config=net_cfg)), params


def primitive_config(cfg) -> PrimitiveConfig:
    """The push and grasp primitives samples are made with: ``cfg`` is a generator config or the
    ``config`` dict of a dataset's manifest (push speed, push length, the fingers' closing ramp, the
    settle's cap; the rest at their defaults; a manifest without the ramp or the cap was made as
    ``primitives.LEGACY_VALUES`` says)."""
    get = cfg.get if isinstance(cfg, dict) else functools.partial(getattr, cfg)
    ramp, settle = "grasp_close_ramp_steps", "settle_max_steps"
    return PrimitiveConfig(push_speed_m_s=get("push_speed_m_s", 0.1), max_push_length_m=get("push_length_m", 0.074),
                           grasp_close_ramp_steps=get(ramp, LEGACY_VALUES[ramp]),
                           settle_max_steps=get(settle, LEGACY_VALUES[settle]))


class _Generator:
    """Compiled batch generator: batch index -> (fields [B, ...], reasons [B]) as numpy."""

    def __init__(self, kind: str, cfg):
        self.kind, self.cfg = kind, cfg
        self.world = make_world(POOLS[cfg.pool], cfg.physics)
        self.pcfg = primitive_config(cfg)
        self.drop_cfg = PrimitiveConfig(settle_max_steps=400)
        devices = distributed.local_devices(cfg.devices, "--devices")
        flag = "pushes_per_scene" if kind == "push" else "grasps_per_scene"
        self.per_scene = getattr(cfg, flag)
        self.num_scenes = cfg.batch // self.per_scene
        if self.num_scenes % len(devices):
            what = f"--batch {cfg.batch}" + (f" / --{flag.replace('_', '-')} {self.per_scene}"
                                             if self.per_scene > 1 else "")
            raise ValueError(f"{what} must be a multiple of the {len(devices)} local devices")
        self.sharding = NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))
        self.base_key = jax.random.key(cfg.seed)
        w = self.world
        if cfg.engine == "cpu":
            self.cpu = CpuBackend(w, self.pcfg)
        # Stages: make scenes (jit) -> settle (engine) -> observe and choose actions (jit) -> act (engine).
        if kind == "push":
            self._scene = jax.jit(jax.vmap(lambda k: make_push_scene(w, cfg, k)))
            self._choose = jax.jit(jax.vmap(lambda k, s: choose_push(cfg, k, render.observe(w, s), s)))
            self._finish = jax.jit(jax.vmap(functools.partial(push_fields, w, cfg)))
            self._act = jax.jit(jax.vmap(functools.partial(sim.push, w, self.pcfg)))
        else:
            self._scene = jax.jit(jax.vmap(self._grasp_scene))
            q_fn, self.gn_params = _policy_q_map_fn(cfg)
            if q_fn is None:
                self._choose = jax.jit(jax.vmap(functools.partial(grasp_fields, w, cfg)))
            else:  # the GN's parameters are an argument, not constants folded into the program
                choose = lambda p, k, s: grasp_fields(w, cfg, k, s, functools.partial(q_fn, p))
                self._choose_gn = jax.jit(jax.vmap(choose, in_axes=(None, 0, 0)))
                self._choose = lambda k, s: self._choose_gn(self.gn_params, k, s)
            self._act = jax.jit(jax.vmap(functools.partial(sim.grasp, w, self.pcfg)))
        self._settle_mjx = jax.jit(jax.vmap(functools.partial(sim.settle, w, self.drop_cfg)))
        if cfg.engine == "cpu":
            self.cpu_drop = CpuBackend(w, self.drop_cfg)

    def _grasp_scene(self, key):
        cfg = self.cfg
        k_scene, k_n = jax.random.split(key)
        n = jax.random.randint(k_n, (), cfg.min_objects, cfg.max_objects + 1)
        scene = scenes.random_drop_scene(k_scene, self.world, jnp.minimum(n, self.world.num_slots),
                                         random_orientation=cfg.random_orientation)
        is_random = jnp.asarray(True)
        if cfg.packed_share > 0:  # extra keys from fold_in: drop-only datasets keep their samples
            k_kind, k_n2, k_p = jax.random.split(jax.random.fold_in(key, 1), 3)
            n_pack = jax.random.randint(k_n2, (), cfg.packed_min_objects, cfg.packed_max_objects + 1)
            packed = scenes.packed_scene(k_p, self.world, jnp.minimum(n_pack, self.world.num_slots))
            is_random = jax.random.uniform(k_kind) >= cfg.packed_share
            scene = tree_where(is_random, scene, packed)
        return scene_to_state(self.world, scene), is_random

    def _settle(self, state):
        if self.cfg.engine == "cpu":
            return jax.tree.map(jnp.asarray, self.cpu_drop.settle(state))
        return self._settle_mjx(state)

    def __call__(self, batch_index: int):
        keys = jax.random.split(jax.random.fold_in(self.base_key, batch_index), 2 * self.cfg.batch)
        keys = jax.device_put(keys.reshape(2, self.cfg.batch),
                              NamedSharding(self.sharding.mesh, PartitionSpec(None, "batch")))
        state, is_random = self._scene(keys[0, : self.num_scenes])
        state = self._settle(state)
        if self.per_scene > 1:  # each settled scene pushed or grasped per_scene times, with its own keys[1]
            state, is_random = jax.tree.map(lambda x: jnp.repeat(jnp.asarray(x), self.per_scene, axis=0),
                                            (state, is_random))
        if self.kind == "push":
            action, random_push, has = self._choose(keys[1], state)
            after = self.cpu.push(state, action) if self.cfg.engine == "cpu" else self._act(state, action)
            after = jax.tree.map(jnp.asarray, after)
            fields, reason = self._finish(state, after, action, is_random, random_push, has)
        else:
            action, fields = self._choose(keys[1], state)
            if self.cfg.engine == "cpu":
                after, success, slot = self.cpu.grasp(state, action)
            else:
                after, success, slot = self._act(state, action)
            fields = dict(fields, success=success, grasped_slot=jnp.asarray(slot, jnp.int8))
            if self.cfg.packed_share > 0:
                fields["random_scene"] = is_random
            reason = jnp.where(jnp.asarray(after.ok), 0, 1).astype(jnp.int8)
        return jax.tree.map(np.asarray, fields), np.asarray(reason)


def _config_dict(cfg) -> dict:
    d = dataclasses.asdict(cfg)
    for k in ("out", "num_samples", "progress", "devices", "coordinator", "num_processes", "process_id"):
        d.pop(k)  # these may change between runs of one dataset
    return d


def check_config(cfg) -> None:
    """Refuse settings that cannot make a dataset (ValueError naming the flag), before any work."""
    def need(ok: bool, msg: str) -> None:
        if not ok:
            raise ValueError(msg)

    need(cfg.pool in POOLS, f"--pool {cfg.pool!r}: unknown pool; known pools: {', '.join(POOLS)}")
    for flag in ("num_samples", "batch", "shard_size"):
        v = getattr(cfg, flag)
        need(v > 0, f"--{flag.replace('_', '-')} must be > 0, got {v}")
    shares = [f for f in ("random_scene_share", "random_push_share", "on_object_share", "packed_share")
              if hasattr(cfg, f)]
    for flag in shares:
        v = getattr(cfg, flag)
        need(0.0 <= v <= 1.0, f"--{flag.replace('_', '-')} must lie in [0, 1], got {v}")
    pairs = [("packed_min_objects", "packed_max_objects", 1), ("min_objects", "max_objects", 0)]
    for lo, hi, least in pairs:
        if hasattr(cfg, lo):
            a, b = getattr(cfg, lo), getattr(cfg, hi)
            need(least <= a <= b, f"--{lo.replace('_', '-')} {a} and --{hi.replace('_', '-')} {b}: "
                                  f"need {least} <= min <= max")
    for flag in ("pushes_per_scene", "grasps_per_scene"):
        if hasattr(cfg, flag):
            n = getattr(cfg, flag)
            need(n >= 1 and cfg.batch % n == 0,
                 f"--{flag.replace('_', '-')} must be >= 1 and divide --batch {cfg.batch}, got {n}")
    for flag in ("push_length_m", "push_speed_m_s", "num_candidates"):
        if hasattr(cfg, flag):
            v = getattr(cfg, flag)
            need(v > 0, f"--{flag.replace('_', '-')} must be > 0, got {v}")
    if getattr(cfg, "policy_gn", ""):  # the on-policy grasp settings count only with a GN to pick by
        need(0.0 <= cfg.policy_share <= 1.0 and 0.0 <= cfg.policy_greedy_share <= 1.0,
             "--policy-share and --policy-greedy-share must lie in [0, 1]")
        need(cfg.policy_power > 0, f"--policy-power must be > 0, got {cfg.policy_power}")


def generate(kind: Literal["push", "grasp"], cfg, process_index: int = 0, process_count: int = 1,
             generator: Callable | None = None) -> dict:
    """Generate (or resume) a dataset in ``cfg.out``; returns the final manifest."""
    check_config(cfg)
    out = cfg.out if process_count == 1 else os.path.join(cfg.out, f"proc-{process_index:05d}")
    os.makedirs(out, exist_ok=True)
    reasons_names = PUSH_DROP_REASONS if kind == "push" else GRASP_DROP_REASONS
    try:
        manifest = ds.read_manifest(out)
        if STRIPPED_KEY in manifest or RESTORED_KEY in manifest:
            raise ds.DatasetError(f"{out}: a copy made by `dataset_images` cannot be extended; generate into "
                                  "the original folder or a new --out")
        # fields added since the data was made count as their defaults (it was made with them), or
        # as the primitives' legacy values
        changed = resume_differences(manifest["config"], _config_dict(cfg), _config_dict(type(cfg)(out=cfg.out)),
                                     legacy=LEGACY_VALUES)
        if manifest["kind"] != kind or changed:
            diff = ", ".join(f"--{k.replace('_', '-')}: {a} on disk, {b} now" for k, a, b in changed)
            raise ds.DatasetError(f"{out}: holds a {manifest['kind']} dataset made with another config ({diff}); "
                                  "pass the values on disk to resume it, or use a new --out")
    except ds.DatasetError as e:
        if "no manifest.json" not in str(e):
            raise
        manifest = dict(format_version=ds.FORMAT_VERSION, kind=kind, config=_config_dict(cfg),
                        process_index=process_index, process_count=process_count,
                        pool=list(POOLS[cfg.pool].slots), shards=[], next_batch=process_index, next_position=0,
                        dropped={r: 0 for r in reasons_names[1:]}, complete=False)
    written = sum(s["count"] for s in manifest["shards"])
    if written >= cfg.num_samples:
        manifest["complete"] = True
        return manifest
    gen = generator or _Generator(kind, cfg)
    t0, written_before = time.perf_counter(), written
    bar = tqdm(total=cfg.num_samples, initial=written, unit="sample", disable=not cfg.progress, smoothing=0.1,
               desc=f"{kind} data")
    buffer: list[tuple[int, int, dict]] = []  # (batch, position, fields) of kept, unwritten samples
    pending: dict[int, np.ndarray] = {}  # batch -> reasons, for batches not fully written yet
    b, skip = manifest["next_batch"], manifest["next_position"]
    dropped = dict(manifest["dropped"])
    step = process_count
    while True:
        need = cfg.num_samples - written
        if len(buffer) < min(cfg.shard_size, need):
            fields, reasons = gen(b)
            pending[b] = reasons
            for pos in np.flatnonzero(reasons == 0):
                if pos >= skip:
                    buffer.append((b, int(pos), {k: v[pos] for k, v in fields.items()}))
            skip = 0
            b += step
            continue
        take = buffer[: min(cfg.shard_size, need)]
        buffer = buffer[len(take):]
        arrays = {k: np.stack([t[2][k] for t in take]) for k in take[0][2]}
        entry = ds.write_shard(out, len(manifest["shards"]), arrays)
        entry["first"] = [take[0][0], take[0][1]]
        written += len(take)
        # the frontier: where the next shard starts; drops are committed for everything before it
        if written >= cfg.num_samples:
            nb, npos = take[-1][0], take[-1][1] + 1
        else:
            nb, npos = (buffer[0][0], buffer[0][1]) if buffer else (b, 0)
        ob, opos = manifest["next_batch"], manifest["next_position"]
        for pb in sorted(pending):
            if pb < ob or pb > nb:
                continue
            reasons = pending[pb]
            lo = opos if pb == ob else 0
            hi = npos if pb == nb else len(reasons)
            for code in range(1, len(reasons_names)):
                dropped[reasons_names[code]] += int(np.sum(reasons[lo:hi] == code))
        pending = {pb: r for pb, r in pending.items() if pb >= nb}
        manifest.update(shards=manifest["shards"] + [entry], next_batch=int(nb), next_position=int(npos),
                        dropped=dropped, complete=written >= cfg.num_samples)
        ds.write_json_atomic(os.path.join(out, ds.MANIFEST), manifest)
        bar.update(len(take))
        if not cfg.progress:  # a log line per shard where there is no bar (batch jobs, a cut run's log)
            dt = time.perf_counter() - t0
            print(f"{kind} data: {entry['name']} written, {written}/{cfg.num_samples} samples, {dt:.1f} s, "
                  f"{(written - written_before) / max(dt, 1e-9):.1f} samples/s", flush=True)
        if written >= cfg.num_samples:
            break
    bar.close()
    elapsed = time.perf_counter() - t0
    manifest["last_run"] = dict(seconds=elapsed, samples_per_s=(written - written_before) / max(elapsed, 1e-9))
    ds.write_json_atomic(os.path.join(out, ds.MANIFEST), manifest)
    return manifest


def merge_manifests(folder: str) -> dict:
    """Join the ``proc-*`` datasets of a multi-host run into one manifest at ``folder``."""
    import glob

    parts = sorted(glob.glob(os.path.join(folder, "proc-*")))
    if not parts:
        raise ds.DatasetError(f"{folder}: no proc-* folders to merge")
    ms = [ds.read_manifest(p) for p in parts]
    merged = dict(ms[0], shards=[], dropped={k: 0 for k in ms[0]["dropped"]},
                  merged_from=[os.path.basename(p) for p in parts])
    for p, m in zip(parts, ms):
        if m["config"] != ms[0]["config"]:
            raise ds.DatasetError(f"{p}: config differs from {parts[0]}")
        for e in m["shards"]:
            merged["shards"].append(dict(e, name=os.path.join(os.path.basename(p), e["name"])))
        for k, v in m["dropped"].items():
            merged["dropped"][k] += v
    merged["complete"] = all(m["complete"] for m in ms)
    ds.write_json_atomic(os.path.join(folder, ds.MANIFEST), merged)
    return merged


def summary(manifest: dict) -> str:
    kept = sum(s["count"] for s in manifest["shards"])
    drops = ", ".join(f"{k} {v}" for k, v in manifest["dropped"].items())
    run = manifest.get("last_run", {})
    return (f"{manifest['kind']}: {kept} samples in {len(manifest['shards'])} shards; dropped: {drops}; "
            f"{run.get('seconds', 0):.1f} s, {run.get('samples_per_s', 0):.1f} samples/s")


@dataclasses.dataclass(frozen=True)
class MergeConfig:
    """Join the ``proc-NNNNN`` datasets of a multi-host run into one manifest."""

    folder: tyro.conf.Positional[str]


def main(argv=None) -> dict:
    from typing import Annotated

    push = Annotated[PushGenConfig, tyro.conf.subcommand("push")]
    grasp = Annotated[GraspGenConfig, tyro.conf.subcommand("grasp")]
    merge = Annotated[MergeConfig, tyro.conf.subcommand("merge")]
    cfg = tyro.cli(Union[push, grasp, merge], args=argv)  # noqa: UP007 (tyro reads the Union at run time)
    if isinstance(cfg, MergeConfig):
        m = merge_manifests(cfg.folder)
        print(f"merged {len(m['merged_from'])} process datasets: " + summary(m))
        return m
    kind = "push" if isinstance(cfg, PushGenConfig) else "grasp"
    check_config(cfg)  # here too, so a bad flag fails before jax.distributed waits for the other processes
    enable_compile_cache()  # a resumed job reads its compiled programs back
    distributed.initialize(cfg.coordinator, cfg.num_processes, cfg.process_id)
    pi, pc = jax.process_index(), jax.process_count()
    if cfg.num_samples < pc:
        raise ValueError(f"--num-samples {cfg.num_samples} is fewer than the {pc} processes; each needs one")
    share = cfg.num_samples // pc + (1 if pi < cfg.num_samples % pc else 0)
    m = generate(kind, dataclasses.replace(cfg, num_samples=share), pi, pc)
    print(summary(m))
    return m


if __name__ == "__main__":
    try:
        main()
    except (ds.DatasetError, ValueError) as e:  # bad folder, config or device count: no traceback
        raise SystemExit(f"error: {e}") from None
