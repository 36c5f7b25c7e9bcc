"""Batched evaluation episodes: clutter removal and target retrieval on benchmark or random scenes.

``evaluate(cfg)`` runs every case x run (x sweep grid point) at once and returns / writes the
results (``results.json``, ``results.md``, strips and MP4s); ``evaluate.py`` is its command line.

Episodes (anchors §5.1, §6): each step, every episode that is still running observes, the planner
decides for all of them in ONE jitted call (vmapped over episodes, and over the hyperparameter
grid), and the chosen primitive is executed:

* C engine (``cpu``): each primitive runs only on the sub-batch of running episodes that chose it.
* MJX engine (``mjx``): push and grasp both run on the full batch (fixed shapes, one compile each)
  and each episode keeps the outcome of the primitive it chose; finished episodes keep their state.

Termination and metrics: ``search.episode_metrics``. Runs of one case differ by the planner key and
an initial-pose jitter applied before settling (each active object: xy uniform in a disc of
``jitter_m`` = 1 mm, yaw uniform in +-``jitter_rad`` = 1 deg). Keys: episode (case c, run r) uses
``fold_in(fold_in(key(seed), c), r)`` split into (jitter, planner); step t uses
``fold_in(planner_key, t)``; every grid point of a sweep reuses the same episode keys (common
random numbers).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import math
import os
import time
from typing import Callable, Literal, Optional

import jax
import jax.numpy as jnp
import numpy as np

from mjx_clutter import geometry, render, scenes
from mjx_clutter.state import Scene, SimState, scene_to_state, state_to_scene
from mjx_clutter.types import Obs, PushAction
from mjx_clutter.world import World, make_world
from search import episode_media, tree_picture
from search.episode_metrics import (
    END_REASONS,
    METRIC_KEYS,
    EpisodeStatus,
    TerminationConfig,
    action_cap,
    push_changed,
    task_metrics,
    update_status,
)
from search.planners import (
    GRASP,
    PUSH,
    PlannerHParams,
    make_dipn_planner,
    make_grasp_only_planner,
    make_one_step_retrieval_planner,
    make_random_push_planner,
    make_vft_planner,
)
from search.grasp_memory import GraspMemoryConfig, MemoryParams, update_avoid, with_grasp_memory, with_inner_params
from search.tree import SearchConfig

PLANNERS = ("auto", "vft", "vft-oracle", "dipn", "one-step", "grasp-only", "random-push")
NAMED_SETS = tuple(scenes.SCENE_SETS) + ("random-30",)

# --------------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """A grid: traced floats (one vmapped program) x static choices (a Python loop). Empty = no sweep.

    Floats map to PlannerHParams / SearchHParams: grasp_q_threshold, push_sum_ratio, push_min_q,
    min_target_px, workspace_margin_m, search_c (c_uct), discount, discount_cons_shallow,
    discount_cons_deep, terminal_q.
    """

    grasp_q_threshold: tuple[float, ...] = ()  # grasp when the (target) Q passes it (VFT 0.8, DIPN 0.7)
    push_sum_ratio: tuple[float, ...] = ()  # DIPN: grasp anyway if ratio x the best push's Q sum < the current sum (0.9) ...
    push_min_q: tuple[float, ...] = ()  # DIPN: ... and the best push's max Q > this (0.5)
    min_target_px: tuple[float, ...] = ()  # VFT legality: the target keeps more than this many pixels (50)
    workspace_margin_m: tuple[float, ...] = ()  # pushes keep objects this far inside the workspace (m)
    search_c: tuple[float, ...] = ()  # VFT: UCT exploration constant C
    discount: tuple[float, ...] = ()  # VFT: discount per push
    discount_cons_shallow: tuple[float, ...] = ()  # VFT: discount of a consecutive push, shallow
    discount_cons_deep: tuple[float, ...] = ()  # VFT: discount of a consecutive push, deep
    terminal_q: tuple[float, ...] = ()  # VFT: a node whose reward (target Q) >= this is terminal
    planner: tuple[str, ...] = ()  # static (each value recompiles): planner names
    iterations: tuple[int, ...] = ()  # static: VFT search iterations
    num_candidates: tuple[int, ...] = ()  # static: push candidates K
    max_depth: tuple[int, ...] = ()  # static: VFT max depth


TRACED_SWEEP = {
    "grasp_q_threshold": ("grasp_q_threshold",), "push_sum_ratio": ("push_sum_ratio",),
    "push_min_q": ("push_min_q",), "min_target_px": ("min_target_px",),
    "workspace_margin_m": ("workspace_margin_m",), "search_c": ("search", "c_uct"),
    "discount": ("search", "discount"), "discount_cons_shallow": ("search", "discount_cons_shallow"),
    "discount_cons_deep": ("search", "discount_cons_deep"), "terminal_q": ("search", "terminal_q"),
}
STATIC_SWEEP = ("planner", "iterations", "num_candidates", "max_depth")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Everything an evaluation needs (every field is a command-line flag of evaluate.py)."""

    scenes: str = "vft-simple"  # vft-simple | vft-hard | dipn-hard | vpg-hard | gopg | random-30 | file | folder
    task: Literal["auto", "removal", "retrieval"] = "auto"  # auto: retrieval if every case has a target
    planner: str = "auto"  # auto (vft for retrieval, dipn for removal) | vft | vft-oracle | dipn | one-step | grasp-only | random-push
    runs: int = 30  # runs per case
    cases: int = 0  # use only the first N cases (0 = all)
    out: str = "runs/eval"  # output folder (results.json, results.md, strips/, videos/)
    engine: Literal["cpu", "mjx"] = "cpu"  # physics: MuJoCo C on the CPU cores, or MJX (GPU)
    pool: str = "auto"  # auto: vft for VFT sets, dipn otherwise (files: the first of vft, dipn that fits)
    # auto (nets/weights/ if present, else random) | random | a checkpoint path (a net it does
    # not hold, e.g. DIPN beside a GN checkpoint, comes from nets/weights/ as with auto)
    weights: str = "auto"
    nets: Literal["real", "stub", "auto"] = "real"  # stub: search.testing heuristics; auto: real iff weights found
    net_size: Literal["full", "tiny"] = "full"  # architecture of randomly initialised nets
    stub_rotations: int = 16  # grasp rotations of the stub GN
    # real GN: grasps that would land a finger on an object, or close the jaws on nothing, get
    # Q = 0 (nets.gn.grasp_check_map; the originals teach their GN the first with collision
    # negatives, which the shipped GN lacks).
    # auto: on for clutter removal (raw maps); off for retrieval, whose target maps keep VFT's
    # own collision pads (on there, VFT hard one-step lost 3 of 22 episodes: docs/results.md)
    finger_check: Literal["auto", "on", "off"] = "auto"
    # with the finger check: grasps whose closing jaws sweep nothing higher than this (m) get
    # Q = 0 too, i.e. grasps on bare table (nets.gn.jaws_hold_map); 0 = off
    empty_jaws_m: float = 0.01
    # real GN: grasps whose closing jaws sweep over two objects get Q = 0 (nets.gn.one_object_map,
    # from the segmentation); auto: on for clutter removal. Off by default: on DIPN hard it did
    # not raise grasp success (79.9 %, was 79.8 %) and completion fell to 90 % (docs/results.md)
    one_object_check: Literal["auto", "on", "off"] = "off"
    seed: int = 0  # fixes the scenes' jitter, the planner keys, random-30 drops
    jitter_m: float = 0.001  # initial position jitter per object before settling (m)
    jitter_rad: float = math.radians(1.0)  # initial yaw jitter per object before settling (rad)
    num_candidates: int = 64  # K push candidates per expansion / one-step decision
    iterations: int = 150  # VFT search iterations
    max_depth: int = 4  # VFT: pushes along a tree path
    rollout: Literal["random", "none"] = "random"  # VFT roll-outs: random legal pushes, or none
    # VFT: "all" scores every predicted child with GN, "visited" only the children the search
    # reads (same decisions, about K / max_depth times fewer GN calls); auto = visited with
    # random roll-outs (rollout "none" ranks all children, so it needs "all")
    score_children: Literal["auto", "all", "visited"] = "auto"
    # with "visited": roll-out steps after the first draw their legal push predicting this many
    # candidates at a time instead of all K (same roll-out distribution; 0 = all K)
    rollout_candidates: int = 8
    random_scenes: int = 10  # random-30: number of scenes
    random_objects: int = 30  # random-30: objects per scene
    settle_rounds: int = 1  # settle calls before the first action (random-30 cases come settled)
    candidate_batch: int = 0  # VFT: children predicted per chunk of an expansion (0 = all K at once; bounds memory)
    gn_rotation_batch: int = 0  # GN rotations per pass (0 = all 16 at once; bounds memory)
    plan_batch: int = -1  # episodes planned together: 0 = all (vmap), k = lax.map over chunks of k; -1 = 1 on CPU, else 0
    termination: TerminationConfig = TerminationConfig()
    # no retry of a grasp that failed on a scene it did not change (search/grasp_memory.py)
    grasp_memory: GraspMemoryConfig = GraspMemoryConfig()
    sweep: SweepConfig = SweepConfig()  # a grid over planner settings, one table row per point
    strips: bool = True  # image strip for the first run of each case
    videos: bool = True  # MP4 for the first run of each case
    preset: str = "none"  # none | demo (see evaluate.py)
    quiet: bool = False  # no progress output


def demo_config() -> EvalConfig:
    """CPU demo: 3 VFT simple cases x 2 runs, small search, C engine (<= 10 min on 2 cores)."""
    return EvalConfig(scenes="vft-simple", cases=3, runs=2, out="runs/demo-eval", engine="cpu", nets="auto",
                      stub_rotations=4, num_candidates=8, iterations=3, max_depth=2, rollout="none", preset="demo",
                      termination=TerminationConfig(max_actions=8))


PRESETS: dict[str, Callable[[], EvalConfig]] = {"none": EvalConfig, "demo": demo_config}

# --------------------------------------------------------------------------------------------
# paper numbers (anchors §7; seed-paper-summary.md Table I for DIPN's real-robot clutter removal)
# --------------------------------------------------------------------------------------------

PAPER: dict[str, dict] = {
    "vft-simple": dict(source="VFT-paper Table I (sim, 10 go-PG cases, 30 runs)", task="retrieval", rows={
        "gc-VPG": dict(completion=0.893, grasp_success=0.417, num_actions=5.78),
        "go-PGN": dict(completion=0.990, grasp_success=0.902, num_actions=2.77),
        "DIPN (one-step)": dict(completion=1.0, grasp_success=1.0, num_actions=2.30),
        "VFT": dict(completion=1.0, grasp_success=1.0, num_actions=2.00)}),
    "vft-hard": dict(source="VFT-paper Table II (sim, 22 hard cases, 30 runs)", task="retrieval", rows={
        "DIPN (one-step)": dict(completion=1.0, grasp_success=0.983, num_actions=4.31),
        "VFT": dict(completion=1.0, grasp_success=0.988, num_actions=2.45)}),
    "gopg": dict(source="go-PG paper Table I (challenging, CoppeliaSim)", task="retrieval", rows={
        "Grasping-only": dict(completion=0.788, grasp_success=0.290, num_actions=7.48),
        "gc-VPG": dict(completion=0.893, grasp_success=0.417, num_actions=5.78),
        "GTI": dict(completion=0.950, grasp_success=0.704, num_actions=4.33),
        "go-PG": dict(completion=0.990, grasp_success=0.900, num_actions=2.77)}),
    "dipn-hard": dict(source="DIPN real-robot Table I, hard (seed-paper-summary.md)", task="removal", rows={
        "VPG": dict(completion=0.640, grasp_success=0.690, action_efficiency=0.478),
        "DIPN+GN": dict(completion=0.980, grasp_success=0.899, action_efficiency=0.782)}),
    "random-30": dict(source="DIPN real-robot Table I, random (seed-paper-summary.md)", task="removal", rows={
        "VPG": dict(completion=0.800, grasp_success=0.790, action_efficiency=0.679),
        "DIPN+GN": dict(completion=1.0, grasp_success=0.940, action_efficiency=0.982)}),
}
PAPER["vpg-hard"] = dict(PAPER["dipn-hard"], source="DIPN real-robot Table I, hard (DIPN's re-made VPG cases)")
PAPER_METHOD = {"vft": "VFT", "vft-oracle": "VFT", "one-step": "DIPN (one-step)", "dipn": "DIPN+GN",
                "grasp-only": "Grasping-only"}

# --------------------------------------------------------------------------------------------
# cases
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Case:
    name: str
    source: str  # file path or "random-30:<i>"
    scene: Scene
    num_objects: int
    has_target: bool


def default_pool(scene_set: str) -> str:
    if scene_set.startswith("vft"):
        return "vft"
    if scene_set in NAMED_SETS:
        return "dipn"
    return "auto"


def _load_file(world: World, path: str, target_line: Optional[int]) -> Scene:
    if target_line is None:
        return scenes.load_scene(world, path)
    objects, _ = scenes.parse_scene_file(path)
    target = next((i for i, o in enumerate(objects) if o["index"] == target_line), -1)
    return scenes.scene_from_objects(world, objects, target, where=path)


def drop_one_by_one(world: World, engine: "Engine", state: SimState, rng: np.random.Generator, *,
                    drop_z_m: float = 0.15, gap_m: float = 0.02, margin_m: float = 0.02,
                    redrops: int = 10, shrink_m: float = 0.1, final_rounds: int = 3) -> SimState:
    """Settle random drops [B] as the originals make them: one object at a time onto the pile.

    ``state`` holds each scene's objects at their drop (x, y) and orientation (heights are
    ignored). In a random order per scene, each object is let go from ``drop_z_m`` (DIPN: 0.15
    m; higher when the pile is, ``gap_m`` above its top) and the scene settles before the next.
    Then, as a person resetting the table would, every object whose centre rests outside the
    workspace shrunk by ``margin_m`` is dropped again at a uniform (x, y) of the workspace shrunk
    by ``shrink_m``, up to ``redrops`` times; objects still outside are taken off the table (their
    slots parked), so the scene's object count is what rests inside. Numpy in and out.
    """
    from mjx_clutter import sim

    st = jax.tree.map(np.array, state)
    o = world.num_slots
    half_h = np.asarray(world.half_height_m, np.float64)
    goal = np.asarray(st.active).copy()
    q_drop = np.array(st.qpos[:, : 7 * o]).reshape(-1, o, 7)
    park = np.concatenate([np.asarray(world.park_pos), np.tile([1.0, 0.0, 0.0, 0.0], (o, 1))], -1)

    def place(st, where: np.ndarray, xy: np.ndarray, quat: np.ndarray) -> SimState:
        """Put the objects of ``where`` [B, O] at xy/quat, one above the other over the pile."""
        q = np.array(st.qpos[:, : 7 * o]).reshape(-1, o, 7)
        active = np.asarray(st.active) & ~where
        for b in np.flatnonzero(where.any(1)):
            top = float(np.max(q[b, active[b], 2] + half_h[active[b]])) if active[b].any() else 0.0
            z = max(drop_z_m, top + gap_m)
            for i in np.flatnonzero(where[b]):
                q[b, i, :2], q[b, i, 2], q[b, i, 3:] = xy[b, i], z + half_h[i], quat[b, i]
                z += 2 * half_h[i] + gap_m
        qpos, qvel = np.array(st.qpos), np.array(st.qvel)
        qpos[:, : 7 * o] = q.reshape(len(q), -1)
        qvel[:, : 6 * o] = 0.0
        return st.replace(qpos=qpos.astype(np.float32), qvel=qvel.astype(np.float32),
                          active=np.asarray(st.active) | where)

    # everything parked, then dropped in a random order
    qpos = np.array(st.qpos)
    qpos[:, : 7 * o] = np.tile(park.reshape(-1), (len(qpos), 1))
    st = st.replace(qpos=qpos.astype(np.float32), active=np.zeros_like(goal))
    orders = [rng.permutation(np.flatnonzero(g)) for g in goal]
    for t in range(max(len(x) for x in orders)):
        where = np.zeros_like(goal)
        for b, order in enumerate(orders):
            if t < len(order):
                where[b, order[t]] = True
        st = jax.tree.map(np.array, engine.settle(place(st, where, q_drop[..., :2], q_drop[..., 3:])))

    def outside(st):
        q = st.slot_qpos()
        return np.asarray(st.active) & ~np.asarray(geometry.in_workspace(np.asarray(q[..., :2]), margin_m))

    for _ in range(redrops):
        out = outside(st)
        if not out.any():
            break
        xy = rng.uniform([geometry.X_MIN + shrink_m, geometry.Y_MIN + shrink_m],
                         [geometry.X_MAX - shrink_m, geometry.Y_MAX - shrink_m], size=(len(goal), o, 2))
        yaw = rng.uniform(-np.pi, np.pi, size=(len(goal), o))
        quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], -1)  # float64 (w, x, y, z)
        st = jax.tree.map(np.array, engine.settle(place(st, out, xy, quat)))
    for _ in range(final_rounds):
        st = jax.tree.map(np.array, engine.settle(st))
    out = outside(st)
    if out.any():
        qpos, qvel, active = np.array(st.qpos), np.array(st.qvel), np.array(st.active)
        for b, i in zip(*np.nonzero(out)):
            qb, vb, ab = sim.remove_slot(world, jnp.asarray(qpos[b]), jnp.asarray(qvel[b]), jnp.asarray(active[b]),
                                         int(i))
            qpos[b], qvel[b], active[b] = np.asarray(qb), np.asarray(vb), np.asarray(ab)
        st = st.replace(qpos=qpos, qvel=qvel, active=active)
    return st


def load_cases(cfg: EvalConfig) -> tuple[World, list[Case]]:
    """The world (pool) and the cases of ``cfg.scenes`` (clear errors for bad names / files)."""
    name = cfg.scenes
    pool = cfg.pool if cfg.pool != "auto" else default_pool(name)
    if name == "random-30":
        world = make_world(pool)
        if cfg.random_objects > world.num_slots:
            raise ValueError(f"random-30: {cfg.random_objects} objects need a pool of that many slots; "
                             f"pool {pool!r} has {world.num_slots}")
        n = cfg.random_scenes if cfg.cases <= 0 else min(cfg.cases, cfg.random_scenes)
        key = jax.random.fold_in(jax.random.key(cfg.seed), 1_000_003)
        drops = [scenes.random_drop_scene(jax.random.fold_in(key, i), world, cfg.random_objects) for i in range(n)]
        # dropped one by one and settled here with the C engine (whichever --engine runs the
        # episodes), objects shed over the workspace edge dropped again: all start inside
        state = jax.vmap(lambda sc: scene_to_state(world, sc))(jax.tree.map(lambda *x: jnp.stack(x), *drops))
        state = drop_one_by_one(world, make_engine("cpu", world), jax.tree.map(np.asarray, state),
                                np.random.default_rng([cfg.seed, 1_000_003]))
        cases = []
        for i in range(n):
            st = jax.tree.map(lambda x: jnp.asarray(x[i]), state)
            sc = state_to_scene(st)
            cases.append(Case(f"random-30:{i:02d}", f"random-30:{i}", sc, int(np.sum(st.active)), False))
        return world, cases
    if name not in scenes.SCENE_SETS and not os.path.exists(name):
        raise ValueError(f"--scenes {name!r}: not a scene set ({', '.join(NAMED_SETS)}) nor an existing "
                         f"scene file or folder")
    files = scenes.scene_set_files(name)
    if cfg.cases > 0:
        files = files[: cfg.cases]
    targets = {}
    if name == "gopg":
        targets = {f: scenes.GOPG_TARGETS.get(i) for i, f in enumerate(scenes.scene_set_files(name))}
    pools = [pool] if pool != "auto" else ["vft", "dipn"]
    last_err: Optional[Exception] = None
    for p in pools:
        world = make_world(p)
        try:
            loaded = [_load_file(world, f, targets.get(f)) for f in files]
        except ValueError as e:  # pool too small
            last_err = e
            continue
        cases = []
        for f, sc in zip(files, loaded):
            base = os.path.splitext(os.path.basename(f))[0]
            cases.append(Case(base, f, sc, int(np.asarray(sc.active).sum()), int(sc.target) >= 0))
        return world, cases
    raise ValueError(f"--scenes {name!r}: no pool fits: {last_err}")


def resolve_task(cfg: EvalConfig, cases: list[Case]) -> str:
    if cfg.task != "auto":
        task = cfg.task
    else:
        task = "retrieval" if all(c.has_target for c in cases) else "removal"
    if task == "retrieval":
        missing = [c.name for c in cases if not c.has_target]
        if missing:
            raise ValueError(f"--task retrieval: cases without a target: {missing[:5]} (mark one with '# target N')")
    return task


def resolve_planner(name: str, task: str) -> str:
    if name not in PLANNERS:
        raise ValueError(f"--planner {name!r}: expected one of {PLANNERS}")
    if name == "auto":
        return "vft" if task == "retrieval" else "dipn"
    if task == "removal" and name in ("vft", "vft-oracle", "one-step"):
        raise ValueError(f"--planner {name} needs a target; use --task retrieval or planner dipn / grasp-only / random-push")
    return name


# --------------------------------------------------------------------------------------------
# networks
# --------------------------------------------------------------------------------------------


def _checkpoint_dirs(path: str) -> dict[str, str]:
    """{'gn': dir, 'dipn': dir} found at ``path`` (a checkpoint, or a folder of gn/ and dipn/)."""
    from nets.checkpoint import read_checkpoint_info

    if os.path.isfile(os.path.join(path, "config.json")):
        kind = read_checkpoint_info(path)["kind"]
        return {"gn" if kind == "GNConfig" else "dipn": path}
    found = {k: os.path.join(path, k) for k in ("gn", "dipn") if os.path.isfile(os.path.join(path, k, "config.json"))}
    if not found:
        raise ValueError(f"--weights {path}: expected a checkpoint (config.json) or gn/ and dipn/ checkpoints in it")
    return found


def resolve_weights(spec: str) -> dict[str, str]:
    """Checkpoint dirs for ``--weights``: {} = random init."""
    if spec == "random":
        return {}
    if spec == "auto":  # the shipped defaults of nets.weights, where present
        from nets import weights as shipped

        return {k: str(shipped.path_of(v)) for k, v in shipped.DEFAULTS.items()
                if (shipped.path_of(v) / "config.json").exists()}
    if not os.path.exists(spec):
        raise ValueError(f"--weights {spec}: no such file or folder (use 'random', 'auto' or a checkpoint path)")
    return {**resolve_weights("auto"), **_checkpoint_dirs(spec)}


def check_on(setting: str, task: str) -> bool:
    """Whether a GN map check set to on / off / auto (auto: on for clutter removal only) applies
    to ``task`` (``EvalConfig.finger_check``, ``EvalConfig.one_object_check``)."""
    return setting == "on" or (setting == "auto" and task == "removal")


def load_nets(cfg: EvalConfig, world: World, task: str):
    """(NetFns, params, description dict) for ``cfg.nets`` / ``cfg.weights`` (``task``: removal
    or retrieval, for the finger check's auto setting)."""
    if cfg.empty_jaws_m < 0:
        raise ValueError(f"--empty-jaws-m {cfg.empty_jaws_m}: a height in metres, >= 0 (0 = off)")
    dirs = resolve_weights(cfg.weights)
    use_stub = cfg.nets == "stub" or (cfg.nets == "auto" and not dirs)
    if use_stub:
        from search.testing import stub_nets

        return stub_nets(world.num_slots, num_rotations=cfg.stub_rotations), None, dict(nets="stub")
    from nets.checkpoint import restore_checkpoint
    from nets.dipn import DIPNConfig, init_dipn
    from nets.gn import FingerCheck, GNConfig, init_gn
    from search.models import NetParams, make_net_fns

    if cfg.net_size == "tiny":
        gn_cfg, dipn_cfg = GNConfig.tiny(image_size=geometry.IMAGE_SIZE, padded_size=320), DIPNConfig.small()
    else:
        gn_cfg, dipn_cfg = GNConfig(), DIPNConfig()
    k1, k2 = jax.random.split(jax.random.fold_in(jax.random.key(cfg.seed), 77))
    check, one = check_on(cfg.finger_check, task), check_on(cfg.one_object_check, task)
    desc = dict(nets="real", finger_check=check, empty_jaws_m=cfg.empty_jaws_m if check else 0.0,
                one_object_check=one)
    if "gn" in dirs:
        gn_params, gn_cfg = restore_checkpoint(dirs["gn"])
        desc["gn"] = dirs["gn"]
    else:
        gn_params, desc["gn"] = init_gn(k1, gn_cfg), f"random ({cfg.net_size})"
    if "dipn" in dirs:
        dipn_params, dipn_cfg = restore_checkpoint(dirs["dipn"])
        desc["dipn"] = dirs["dipn"]
    else:
        dipn_params, desc["dipn"] = init_dipn(k2, dipn_cfg, world.num_slots), f"random ({cfg.net_size})"
    finger = FingerCheck(min_held_m=cfg.empty_jaws_m) if check else None
    fns = make_net_fns(gn_cfg, dipn_cfg, finger_check=finger, one_object=one,
                       gn_rotation_batch=cfg.gn_rotation_batch or None)
    return fns, NetParams(gn=gn_params, dipn=dipn_params), desc


# --------------------------------------------------------------------------------------------
# planners and hyperparameters
# --------------------------------------------------------------------------------------------


def build_planner(name: str, nets, num_candidates: int, search_config: SearchConfig, task: str,
                  world: Optional[World] = None, candidate_batch: int = 0, grasp_memory: bool = False):
    """The planner function for a resolved planner name (candidate_batch: VFT's children per
    chunk, 0 = all at once; grasp_memory: the planner takes ``MemoryParams``)."""
    focused = task == "retrieval"
    chunk = candidate_batch or None
    if name == "vft-oracle":
        from search.episode_oracle import make_sim_transition, oracle_net_fns

        onets, sim_tr = oracle_net_fns(nets), make_sim_transition(world)
        if grasp_memory:
            onets, sim_tr = with_grasp_memory(onets), with_inner_params(sim_tr)
        return make_vft_planner(onets, num_candidates, search_config, sim_transition=sim_tr, candidate_batch=chunk)
    if grasp_memory:
        nets = with_grasp_memory(nets)
    if name == "vft":
        return make_vft_planner(nets, num_candidates, search_config, candidate_batch=chunk)
    if name == "dipn":
        return make_dipn_planner(nets, num_candidates)
    if name == "one-step":
        return make_one_step_retrieval_planner(nets, num_candidates)
    if name == "grasp-only":
        return make_grasp_only_planner(nets, target_focused=focused)
    if name == "random-push":
        return make_random_push_planner(nets, num_candidates, target_focused=focused)
    raise ValueError(f"unknown planner {name!r}")


def base_hparams(planner: str) -> PlannerHParams:
    return PlannerHParams.dipn() if planner == "dipn" else PlannerHParams.vft()


def _set_path(hp, path, value):
    if len(path) == 1:
        return hp.replace(**{path[0]: jnp.float32(value)})
    return hp.replace(**{path[0]: _set_path(getattr(hp, path[0]), path[1:], value)})


def traced_grid(sweep: SweepConfig) -> list[dict]:
    """Grid points over the traced sweep fields: list of {field: value} ([{}] if none)."""
    axes = [(k, getattr(sweep, k)) for k in TRACED_SWEEP if getattr(sweep, k)]
    if not axes:
        return [{}]
    return [dict(zip([k for k, _ in axes], vals)) for vals in itertools.product(*[v for _, v in axes])]


def static_grid(sweep: SweepConfig) -> list[dict]:
    axes = [(k, getattr(sweep, k)) for k in STATIC_SWEEP if getattr(sweep, k)]
    if not axes:
        return [{}]
    return [dict(zip([k for k, _ in axes], vals)) for vals in itertools.product(*[v for _, v in axes])]


def stack_hparams(base: PlannerHParams, points: list[dict]) -> PlannerHParams:
    """[H]-batched hyperparameters, one row per grid point."""
    rows = []
    for p in points:
        hp = base
        for k, v in p.items():
            hp = _set_path(hp, TRACED_SWEEP[k], v)
        rows.append(hp)
    return jax.tree.map(lambda *x: jnp.stack(x), *rows)


# --------------------------------------------------------------------------------------------
# engines
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Engine:
    name: str
    push: Callable
    grasp: Callable
    settle: Callable


def make_engine(name: str, world: World) -> Engine:
    if name == "cpu":
        from mjx_clutter.sim_cpu import CpuBackend

        cpu = CpuBackend(world)
        return Engine("cpu", cpu.push, cpu.grasp, cpu.settle)
    if name == "mjx":
        from mjx_clutter import sim

        p, g, s = sim.batched(world)
        return Engine("mjx", p, g, s)
    raise ValueError(f"--engine {name!r}: expected cpu or mjx")


def _take(tree, idx):
    return jax.tree.map(lambda x: np.asarray(x)[idx], tree)


def execute(engine: Engine, state: SimState, kind: np.ndarray, acting: np.ndarray, push: PushAction, grasp):
    """Run each running episode's chosen primitive. Returns (state, success [B], slot [B]) (numpy).

    cpu: each primitive on its sub-batch only; mjx: both on the full batch, then select.
    """
    b = kind.shape[0]
    do_push, do_grasp = acting & (kind == PUSH), acting & (kind == GRASP)
    success, slot = np.zeros(b, bool), np.full(b, -1, np.int32)
    if engine.name == "cpu":
        new = jax.tree.map(lambda x: np.array(x), state)
        for mask, is_push in ((do_push, True), (do_grasp, False)):
            idx = np.flatnonzero(mask)
            if idx.size == 0:
                continue
            sub = _take(state, idx)
            if is_push:
                out = engine.push(sub, _take(push, idx))
            else:
                out, s_ok, s_slot = engine.grasp(sub, _take(grasp, idx))
                success[idx], slot[idx] = np.asarray(s_ok), np.asarray(s_slot)
            for leaf_new, leaf_out in zip(jax.tree.leaves(new), jax.tree.leaves(out)):
                leaf_new[idx] = np.asarray(leaf_out)
        return new, success, slot
    pushed = engine.push(state, push)
    grasped, g_ok, g_slot = engine.grasp(state, grasp)
    sel = lambda m, a, c: jnp.where(jnp.reshape(jnp.asarray(m), (-1,) + (1,) * (jnp.ndim(a) - 1)), a, c)
    new = jax.tree.map(lambda p, g, s: sel(do_push, p, sel(do_grasp, g, s)), pushed, grasped, state)
    success = do_grasp & np.asarray(g_ok)
    slot = np.where(do_grasp, np.asarray(g_slot), -1).astype(np.int32)
    return jax.tree.map(np.asarray, new), success, slot


# --------------------------------------------------------------------------------------------
# episodes
# --------------------------------------------------------------------------------------------


def jitter_scene(key, scene: Scene, jitter_m: float, jitter_rad: float) -> Scene:
    """Every active object moved by xy uniform in a disc of ``jitter_m`` and yaw in +-``jitter_rad``."""
    from search.episode_oracle import _quat_mul

    k1, k2, k3 = jax.random.split(key, 3)
    o = scene.active.shape[0]
    r = jitter_m * jnp.sqrt(jax.random.uniform(k1, (o,)))
    phi = jax.random.uniform(k2, (o,), minval=-jnp.pi, maxval=jnp.pi)
    dyaw = jax.random.uniform(k3, (o,), minval=-jitter_rad, maxval=jitter_rad)
    dxy = jnp.stack([r * jnp.cos(phi), r * jnp.sin(phi)], -1) * scene.active[:, None]
    quat = _quat_mul(geometry.quat_from_yaw(dyaw * scene.active), scene.quat)
    return scene.replace(pos_m=scene.pos_m.at[:, :2].add(dxy), quat=quat)


@dataclasses.dataclass
class BatchResult:
    """Outcome of one batched run over G grid points x E episodes (flattened B = G E)."""

    status: EpisodeStatus
    num_objects: np.ndarray  # [B]
    case_index: np.ndarray  # [B]
    run_index: np.ndarray  # [B]
    grid_index: np.ndarray  # [B]
    plan_s: np.ndarray  # [B] planner seconds attributed to the episode
    decisions: np.ndarray  # [B]
    kinds: np.ndarray  # [B, T] -1 = no action
    media: dict  # episode index -> dict(frames, steps)
    compile_s: float
    plan_wall_s: float
    physics_wall_s: float
    steps: int


def run_batch(world: World, engine: Engine, cases: list[Case], task: str, plan_fn, params, params_axis,
              hparams: PlannerHParams, num_grid: int, cfg: EvalConfig, record: bool = True,
              log: Callable[[str], None] = print, oracle: bool = False,
              memory: Optional[tuple[GraspMemoryConfig, int]] = None,
              foresight_fn: Optional[Callable] = None) -> BatchResult:
    """All cases x runs x grid points as one batch; ``hparams`` has a leading [num_grid] axis.

    ``params_axis``: vmap in_axes of the planner's params over episodes (None = shared).
    oracle: the planner takes ``OracleParams`` (each episode's current state as the search
    root); memory: (its config, the GN's rotations R): the planner takes ``MemoryParams`` with
    each episode's failed-grasp memory. foresight_fn(obs, delta [F, O, 3], active [F, O]) ->
    colour [F, H, W, 3]: pictures ``out.info["foresight"]`` (the planners that report it) in the
    recorded episodes' push steps.
    """
    runs, n_cases = cfg.runs, len(cases)
    e = n_cases * runs
    b = num_grid * e
    case_idx = np.repeat(np.arange(n_cases), runs)
    run_idx = np.tile(np.arange(runs), n_cases)
    root = jax.random.key(cfg.seed)
    ep_keys = jnp.stack([jax.random.fold_in(jax.random.fold_in(root, int(c)), int(r)) for c, r in zip(case_idx, run_idx)])
    k_jit, k_plan = jax.vmap(lambda k: tuple(jax.random.split(k)))(ep_keys)
    scene_b = jax.tree.map(lambda *x: jnp.stack(x), *[cases[c].scene for c in case_idx])
    scene_b = jax.vmap(functools.partial(jitter_scene, jitter_m=cfg.jitter_m, jitter_rad=cfg.jitter_rad))(k_jit, scene_b)
    state = jax.jit(jax.vmap(lambda s: scene_to_state(world, s)))(scene_b)
    state = jax.tree.map(lambda x: np.asarray(jnp.tile(x, (num_grid,) + (1,) * (x.ndim - 1))), state)
    rounds = cfg.settle_rounds  # random-30 cases come settled (load_cases)
    t0 = time.perf_counter()
    for _ in range(rounds):
        state = jax.tree.map(np.asarray, engine.settle(state))
    physics_s = time.perf_counter() - t0
    k_plan = jnp.tile(k_plan, (num_grid,))
    num_objects = np.tile(np.array([cases[c].num_objects for c in case_idx]), num_grid)
    target = np.asarray(state.target).astype(np.int32)
    target = np.where(target >= 0, target, 0) if task == "removal" else target
    cap = action_cap(task, num_objects, cfg.termination)
    t_max = int(cap.max())

    observe = jax.jit(jax.vmap(lambda s: render.observe(world, s)))
    in_inner = (params_axis, 0, 0, 0, 0, None, 0, 0)
    in_outer = (params_axis, 0, 0, 0, 0, 0, 0, 0, 0)  # the last: acting [G, E]
    plan_batch = cfg.plan_batch if cfg.plan_batch >= 0 else (1 if jax.default_backend() == "cpu" else 0)
    batched = jax.jit(batch_over_grid(over_episodes(plan_fn, in_inner, plan_batch), in_outer, num_grid))
    grid = lambda x: jnp.reshape(jnp.asarray(x), (num_grid, e) + jnp.shape(x)[1:])
    flat = lambda x: np.asarray(x).reshape((b,) + np.shape(x)[2:])

    status = EpisodeStatus.start(b)
    prev_push = PushAction.make(np.zeros((b, 2), np.float32), np.zeros(b, np.float32))
    prev_valid = np.zeros(b, bool)
    plan_s, decisions = np.zeros(b), np.zeros(b, np.int64)
    kinds = np.full((b, t_max), -1, np.int32)
    recorded = [i for i in range(e) if run_idx[i] == 0] if record else []
    media = {i: dict(frames=[], steps=[]) for i in recorded}
    rec_rows = jnp.asarray(recorded, jnp.int32)  # recorded episodes are grid point 0's: flat index = row
    obs = observe(state)
    avoid = np.zeros((b, memory[1]) + tuple(obs.depth.shape[1:]), bool) if memory else None
    for i in recorded:
        media[i]["frames"].append(np.asarray(obs.colour[i]))
    compiled, compile_s, plan_wall = None, 0.0, 0.0
    t = 0
    for t in range(t_max):
        acting = ~status.done
        if not acting.any():
            break
        keys = jax.vmap(jax.random.fold_in, (0, None))(k_plan, t)
        p = params_fn_root(params, state, grid) if oracle else params
        if memory:
            p = MemoryParams(inner=p, avoid=grid(avoid))
        args = (p, grid(keys), jax.tree.map(grid, obs), grid(state.active), grid(target), hparams,
                jax.tree.map(grid, prev_push), grid(prev_valid), grid(acting))
        if compiled is None:
            tc = time.perf_counter()
            compiled = batched.lower(*args).compile()
            compile_s = time.perf_counter() - tc
        tp = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        wall = time.perf_counter() - tp
        plan_wall += wall
        plan_s[acting] += wall / acting.sum()
        decisions[acting] += 1
        kind = flat(out.kind).astype(np.int32)
        push_a = jax.tree.map(flat, out.push)
        grasp_a = jax.tree.map(flat, out.grasp)
        poses_before = np.asarray(state.poses())
        active_before = np.asarray(state.active)
        obs_plan = obs
        tp = time.perf_counter()
        state, success, slot = execute(engine, state, kind, acting, push_a, grasp_a)
        physics_s += time.perf_counter() - tp
        obs = observe(state)
        changed = push_changed(poses_before, np.asarray(state.poses()), active_before,
                               cfg.termination.moved_m, cfg.termination.moved_rad)
        seg = np.asarray(obs.seg)
        occupied = (seg > 0).sum((1, 2))
        target_px = (seg == (target[:, None, None] + 1)).sum((1, 2))
        grasped_target = slot == target
        if task == "retrieval":
            goal = (kind == GRASP) & success & grasped_target
            lost = (target_px < cfg.termination.lost_px) & ~goal
        else:
            goal = occupied < cfg.termination.lost_px
            lost = np.zeros(b, bool)
        # the recorded episodes' rows (grid point 0), gathered on the device: to the host once per step
        pics = ({k: jax.tree.map(lambda x: np.asarray(x[0][rec_rows]), out.info[k])
                 for k in ("foresight", "tree", "searched") if k in out.info} if recorded else {})
        for j, i in enumerate(recorded):
            if acting[i]:
                m = media[i]
                m["steps"].append(dict(kind="push" if kind[i] == PUSH else "grasp",
                                       push=(push_a.start_xy_m[i], np.asarray(push_a.end_xy_m)[i]),
                                       grasp=(grasp_a.xy_m[i], float(grasp_a.angle_rad[i])),
                                       success=bool(success[i]), changed=bool(changed[i])))
                if foresight_fn is not None and kind[i] == PUSH and "foresight" in pics:
                    m["steps"][-1]["foresight"] = foresight_pictures(
                        foresight_fn, jax.tree.map(lambda x: x[i], obs_plan), {k: v[j] for k, v in pics["foresight"].items()})
                if "tree" in pics and bool(pics["searched"][j]):
                    m["steps"][-1]["tree"] = {k: v[j] for k, v in pics["tree"].items()}
                m["frames"].append(np.asarray(obs.colour[i]))
        if memory:
            failed_unchanged = acting & (kind == GRASP) & ~success & ~changed
            avoid = update_avoid(avoid, failed_unchanged, acting & ~failed_unchanged,
                                 np.asarray(grasp_a.xy_m), np.asarray(grasp_a.angle_rad), memory[0])
        kinds[acting, t] = kind[acting]
        status = update_status(status, acting, kind, success, grasped_target, changed, goal, lost,
                               np.asarray(state.ok), cap, cfg.termination)
        pushed_now = acting & (kind == PUSH)
        prev_push = jax.tree.map(lambda new, old: np.where(pushed_now.reshape((-1,) + (1,) * (np.ndim(new) - 1)), new, old),
                                 push_a, prev_push)
        prev_valid = np.where(acting, pushed_now, prev_valid)
        if not cfg.quiet:
            log(f"step {t + 1}/{t_max}: {int(acting.sum())} running, plan {wall:.2f}s"
                + (f" (compile {compile_s:.1f}s)" if t == 0 else ""))
    return BatchResult(status, num_objects, np.tile(case_idx, num_grid), np.tile(run_idx, num_grid),
                       np.repeat(np.arange(num_grid), e), plan_s, decisions, kinds[:, : t + 1], media,
                       compile_s, plan_wall, physics_s, t + 1)


def foresight_pictures(foresight_fn: Callable, obs: Obs, fs: dict) -> list[dict]:
    """One episode's visited best root children (``fs``: its ``info["foresight"]``, numpy) as
    dicts (colour [H, W, 3] uint8 imagined from ``obs``, push (start, end) in metres, value,
    visits), best first."""
    if not fs["valid"].any():
        return []
    colour = np.asarray(foresight_fn(obs, fs["delta"], fs["active"]))
    return [dict(colour=colour[j], push=(fs["push_start_m"][j], fs["push_end_m"][j]),
                 value=float(fs["value"][j]), visits=int(fs["visits"][j]))
            for j in np.flatnonzero(fs["valid"])]


def make_foresight_fn(nets) -> Callable:
    """foresight_fn for ``run_batch``: the imagination of each child state from the observation."""
    return jax.jit(jax.vmap(lambda obs, d, a: nets.imagine_fn(obs, d, a).colour, in_axes=(None, 0, 0)))


def _leaf_axes(arg, ax):
    """(leaves of ``arg``, the mapped axis of each leaf (None = shared), treedef) for a vmap
    ``in_axes`` entry ``ax``: None, an int, or a pytree prefix of ``arg`` such as
    ``OracleParams(nets=None, root=0)``."""
    leaves, treedef = jax.tree.flatten(arg)
    if ax is None or isinstance(ax, int):
        return leaves, [ax] * len(leaves), treedef
    marks = jax.tree.map(lambda a, sub: jax.tree.map(lambda _: -1 if a is None else a, sub), ax, arg,
                         is_leaf=lambda x: x is None)
    return leaves, [None if m == -1 else m for m in jax.tree.leaves(marks)], treedef


def _split_mapped(args, in_axes):
    """(the leaves mapped along axis 0, rebuild(mapped leaves) -> args) for ``in_axes``."""
    parts = [_leaf_axes(a, ax) for a, ax in zip(args, in_axes)]
    if any(ax not in (None, 0) for _, axes, _ in parts for ax in axes):
        raise ValueError(f"episode axes must be 0 or None, got {in_axes}")
    mapped = [leaf for leaves, axes, _ in parts for leaf, ax in zip(leaves, axes) if ax is not None]

    def rebuild(xs):
        it = iter(xs)
        return [jax.tree.unflatten(td, [next(it) if ax is not None else leaf for leaf, ax in zip(leaves, axes)])
                for leaves, axes, td in parts]

    return mapped, rebuild


def over_episodes(plan_fn, in_axes: tuple, plan_batch: int):
    """``f(*plan_args, acting [E]) -> decisions [E]``: ``plan_fn`` over the episode axis.

    plan_batch 0: ``vmap`` over all episodes (GPU). plan_batch k: ``lax.map`` over chunks of k; with
    k = 1 finished episodes are skipped (``lax.cond``). On CPU a vmapped search pays for both sides
    of every data-dependent branch (``lax.cond`` becomes a select) in every episode. ``in_axes``
    entries may be pytree prefixes (the physics oracle's ``OracleParams(nets=None, root=0)``).
    """
    if plan_batch <= 0:
        return lambda *args: jax.vmap(plan_fn, in_axes=in_axes)(*args[:-1])

    def mapped(*args):
        args, acting = args[:-1], args[-1]
        xs, rebuild = _split_mapped(args, in_axes)

        if plan_batch > 1:
            return jax.lax.map(lambda x: plan_fn(*rebuild(x)), xs, batch_size=plan_batch)

        def one(xa):
            x, act = xa
            out_shape = jax.eval_shape(plan_fn, *rebuild(x))
            idle = lambda: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), out_shape)  # noqa: E731
            return jax.lax.cond(act, lambda: plan_fn(*rebuild(x)), idle)

        return jax.lax.map(one, (xs, acting))

    return mapped


def batch_over_grid(inner, in_axes: tuple, num_grid: int):
    """``inner`` over the leading grid axis; one grid point is squeezed rather than vmapped, so the
    branches inside a chunked search stay real branches."""
    if num_grid > 1:
        return jax.vmap(inner, in_axes=in_axes)

    def squeezed(*args):
        xs, rebuild = _split_mapped(args, in_axes)
        return jax.tree.map(lambda x: x[None], inner(*rebuild([x[0] for x in xs])))

    return squeezed


def grasp_rotations(nets, params, world: World, cases: list) -> int:
    """R of the GN maps ``nets`` gives (shape only, nothing runs)."""
    obs = lambda: render.observe(world, scene_to_state(world, cases[0].scene))
    return int(jax.eval_shape(lambda: nets.grasp_q_fn(params, obs())).shape[0])


def params_fn_root(params, state: SimState, grid):
    """Physics-oracle params: the network params plus each episode's current state."""
    from search.episode_oracle import OracleParams

    return OracleParams(nets=params, root=jax.tree.map(grid, state))


# --------------------------------------------------------------------------------------------
# summaries
# --------------------------------------------------------------------------------------------


def _subset(status: EpisodeStatus, m: np.ndarray) -> EpisodeStatus:
    return EpisodeStatus(**{f.name: getattr(status, f.name)[m] for f in dataclasses.fields(EpisodeStatus)})


def summarise(res: BatchResult, cases: list[Case], task: str, grid: int) -> tuple[dict, dict]:
    """(per-case metrics, total metrics) of grid point ``grid``."""
    per_case = {}
    g = res.grid_index == grid
    for c, case in enumerate(cases):
        m = g & (res.case_index == c)
        per_case[case.name] = task_metrics(task, res.num_objects[m], _subset(res.status, m),
                                           float(res.plan_s[m].sum()), int(res.decisions[m].sum()))
    total = task_metrics(task, res.num_objects[g], _subset(res.status, g), float(res.plan_s[g].sum()),
                         int(res.decisions[g].sum()))
    reasons = res.status.end_reason[g]
    total["end_reasons"] = {END_REASONS[k]: int((reasons == k).sum()) for k in END_REASONS if (reasons == k).any()}
    return per_case, total


def _fmt(key: str, v) -> str:
    if v is None:
        return "-"
    if key in ("completion", "grasp_success", "action_efficiency"):
        return f"{100 * v:.1f}%"
    if key == "planning_s_per_decision":
        return f"{v:.3f}"
    return f"{v:.2f}"


def markdown_table(rows: list[tuple[str, dict]], keys=METRIC_KEYS) -> str:
    """Rows (label, metrics) -> a markdown table (fractions as %)."""
    head = "| | " + " | ".join(keys) + " |"
    sep = "|---" * (len(keys) + 1) + "|"
    body = ["| " + label + " | " + " | ".join(_fmt(k, m.get(k)) for k in keys) + " |" for label, m in rows]
    return "\n".join([head, sep] + body)


def paper_rows(scene_set: str, task: str) -> list[tuple[str, dict]]:
    p = PAPER.get(scene_set)
    if p is None or p["task"] != task:
        return []
    return [(f"paper: {name}", m) for name, m in p["rows"].items()]


# --------------------------------------------------------------------------------------------
# top level
# --------------------------------------------------------------------------------------------


def evaluate(cfg: EvalConfig, log: Callable[[str], None] = print) -> dict:
    """Run the evaluation of ``cfg``; writes results.json, results.md, strips/ and videos/ under
    ``cfg.out`` and returns the results dict."""
    t_start = time.perf_counter()
    if cfg.runs < 1:
        raise ValueError("--runs must be >= 1")
    world, cases = load_cases(cfg)
    task = resolve_task(cfg, cases)
    engine = make_engine(cfg.engine, world)
    nets, params, net_desc = load_nets(cfg, world, task)
    points = traced_grid(cfg.sweep)
    memory = (cfg.grasp_memory, grasp_rotations(nets, params, world, cases)) if cfg.grasp_memory.on else None
    rows, first = [], None
    for static in static_grid(cfg.sweep):
        planner = resolve_planner(static.get("planner", cfg.planner), task)
        score = cfg.score_children
        if score == "auto":
            score = "visited" if cfg.rollout == "random" else "all"
        search_cfg = SearchConfig(num_iterations=static.get("iterations", cfg.iterations),
                                  max_depth=static.get("max_depth", cfg.max_depth), rollout=cfg.rollout,
                                  score_children=score,
                                  rollout_candidates=cfg.rollout_candidates if score == "visited" else 0)
        k = static.get("num_candidates", cfg.num_candidates)
        plan_fn = build_planner(planner, nets, k, search_cfg, task, world, cfg.candidate_batch, cfg.grasp_memory.on)
        if planner == "vft-oracle" and cfg.engine != "mjx" and not cfg.quiet:
            log("note: vft-oracle simulates its search in MJX whatever --engine says")
        hp = stack_hparams(base_hparams(planner), points)
        p_axis = None
        if planner == "vft-oracle":
            from search.episode_oracle import OracleParams

            p_axis = OracleParams(nets=None, root=0)
        if memory:
            p_axis = MemoryParams(inner=p_axis, avoid=0)
        if not cfg.quiet:
            log(f"{planner} on {len(cases)} cases x {cfg.runs} runs x {len(points)} grid points, task {task}, "
                f"engine {cfg.engine}, nets {net_desc}")
        res = run_batch(world, engine, cases, task, plan_fn, params, p_axis, hp, len(points), cfg,
                        record=first is None and (cfg.strips or cfg.videos), log=log,
                        oracle=planner == "vft-oracle", memory=memory,
                        foresight_fn=make_foresight_fn(nets))
        for gi, pt in enumerate(points):
            per_case, total = summarise(res, cases, task, gi)
            rows.append(dict(params=dict(static, **pt), planner=planner, cases=per_case, total=total,
                             compile_s=res.compile_s, plan_wall_s=res.plan_wall_s,
                             physics_wall_s=res.physics_wall_s, steps=res.steps))
        if first is None:
            first = (res, planner)
    res0, planner0 = first
    method = PAPER_METHOD.get(planner0)
    paper = PAPER.get(cfg.scenes) if PAPER.get(cfg.scenes, {}).get("task") == task else None
    g0 = res0.grid_index == 0
    episodes = [dict(case=cases[int(res0.case_index[i])].name, run=int(res0.run_index[i]),
                     grid=int(res0.grid_index[i]), num_objects=int(res0.num_objects[i]),
                     actions=int(res0.status.actions[i]), grasps=int(res0.status.grasps[i]),
                     grasp_successes=int(res0.status.grasp_successes[i]), pushes=int(res0.status.pushes[i]),
                     retrieved=bool(res0.status.retrieved[i]), end_reason=END_REASONS[int(res0.status.end_reason[i])],
                     plan_s=float(res0.plan_s[i]))
                for i in range(len(g0))]
    results = dict(
        task=task, planner=planner0, engine=cfg.engine, scenes=cfg.scenes, pool=cfg.pool if cfg.pool != "auto" else default_pool(cfg.scenes),
        nets=net_desc, seeds=dict(seed=cfg.seed, rule="episode (case c, run r): fold_in(fold_in(key(seed), c), r)"),
        cases=rows[0]["cases"], total=rows[0]["total"],
        paper=dict(paper, compare_with=method if method in paper["rows"] else None) if paper else None,
        sweep=rows if len(rows) > 1 else [],
        episodes=episodes,
        config=dataclasses.asdict(cfg),
        wall_s=None,
    )
    os.makedirs(cfg.out, exist_ok=True)
    pics = write_media(res0, cases, cfg) if cfg.strips or cfg.videos else []
    if cfg.videos and "videos" not in pics and any(m["steps"] for m in res0.media.values()) and not cfg.quiet:
        log("note: OpenCV could not open an MP4 (mp4v) writer here; no videos written")
    results["wall_s"] = time.perf_counter() - t_start
    md = results_markdown(results, rows, cases)
    with open(os.path.join(cfg.out, "results.json"), "w") as f:
        json.dump(results, f, indent=1, default=_json_default)
    with open(os.path.join(cfg.out, "results.md"), "w") as f:
        f.write(md + "\n")
    if not cfg.quiet:
        log(md)
        log(f"wrote {os.path.join(cfg.out, 'results.json')} and results.md"
            + (f", pictures in {', '.join(d + '/' for d in pics)}" if pics else "")
            + f" ({results['wall_s']:.1f} s)")
    return results


def _json_default(x):
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


def results_markdown(results: dict, rows: list[dict], cases: list[Case]) -> str:
    out = [f"# {results['planner']} on {results['scenes']} ({results['task']}, engine {results['engine']}, "
           f"nets {results['nets']})", ""]
    if len(rows) > 1:
        out += ["## Sweep (totals)", "",
                markdown_table([(", ".join(f"{k}={v}" for k, v in r["params"].items()) or "base", r["total"])
                                for r in rows]), ""]
    out += ["## Per case" + (" (first grid point)" if len(rows) > 1 else ""), "",
            markdown_table([(c, m) for c, m in results["cases"].items()]), ""]
    out += ["## Total", "", markdown_table([("ours: " + results["planner"], results["total"])]
                                           + paper_rows(results["scenes"], results["task"])), ""]
    if results["paper"]:
        out.append(f"Paper numbers: {results['paper']['source']}; compare with "
                   f"{results['paper']['compare_with'] or '-'}.")
    out.append(f"End reasons: {results['total'].get('end_reasons')}")
    return "\n".join(out)


def write_media(res: BatchResult, cases: list[Case], cfg: EvalConfig) -> list[str]:
    """Strip (PNG) and MP4 of the first run of each case, and (VFT) its search trees, one per
    searched decision, in trees/<case>.png. Returns the folders written to."""
    written: set[str] = set()
    for i, m in res.media.items():
        if not m["steps"]:
            continue
        name = cases[int(res.case_index[i])].name
        panels = episode_media.episode_panels(m["frames"], m["steps"], name)
        if cfg.strips:
            episode_media.write_strip(os.path.join(cfg.out, "strips", f"{name}.png"), panels)
            written.add("strips")
        if cfg.videos and episode_media.write_video(os.path.join(cfg.out, "videos", f"{name}.mp4"), panels):
            written.add("videos")
        trees = [(f"{name} step {t + 1}", st["tree"]) for t, st in enumerate(m["steps"]) if "tree" in st]
        if cfg.strips and trees:
            tree_picture.write_trees(os.path.join(cfg.out, "trees", f"{name}.png"), trees)
            written.add("trees")
    return [d for d in ("strips", "videos", "trees") if d in written]
