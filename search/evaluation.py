"""Evaluation: clutter removal and target retrieval on benchmark or random scenes, with the papers' metrics.

``evaluate(cfg)`` loads the cases and the nets, builds the planner, runs every case x run (x sweep
grid point) at once through ``search.episode_runner.run_batch``, and returns / writes the results
(``results.json``, ``results.md``, strips, MP4s and search trees); ``evaluate.py`` is its command
line. Termination and metrics: ``search.episode_metrics`` (anchors §5.1, §6). Runs of one case
differ by the planner key and an initial-pose jitter applied before settling (each active object:
xy uniform in a disc of ``jitter_m`` = 1 mm, yaw uniform in +-``jitter_rad`` = 1 deg); every grid
point of a sweep reuses the same episode keys (common random numbers).
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import math
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from mjx_clutter import geometry, scenes
from mjx_clutter.primitives import PrimitiveConfig
from mjx_clutter.state import Scene, scene_to_state, state_to_scene
from mjx_clutter.world import PhysicsConfig, World, make_world
from search import episode_media, evaluation_resume, tree_picture
from search.episode_metrics import (
    END_REASONS,
    METRIC_KEYS,
    EpisodeStatus,
    TerminationConfig,
    grasps_by_q_markdown,
    imagined_vs_real,
    task_metrics,
)
from search.episode_runner import (
    BatchResult,
    Case,
    drop_one_by_one,
    grasp_rotations,
    make_engine,
    make_foresight_fn,
    resolve_push_streak_limit,
    run_batch,
)
from search.grasp_memory import GraspMemoryConfig, MemoryParams, with_grasp_memory, with_inner_params
from search.planners import (
    PlannerHParams,
    make_dipn_planner,
    make_grasp_only_planner,
    make_one_step_retrieval_planner,
    make_random_push_planner,
    make_vft_planner,
)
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
    # DIPN: grasp anyway if ratio x the best push's Q sum < the current sum (0.9) ...
    push_sum_ratio: tuple[float, ...] = ()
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
    # auto (vft for retrieval, dipn for removal) | vft | vft-oracle | dipn | one-step | grasp-only | random-push
    planner: str = "auto"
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
    # real GN: score each grasp as the mean of its rotations k and k + R/2 (the same grasp;
    # nets.gn.GNConfig.twin_mean); auto: as the checkpoint's config says
    gn_twin_mean: Literal["auto", "on", "off"] = "auto"
    # real nets' compute dtype (parameters stay float32): bfloat16 runs the convs and matrix products
    # on a GPU's tensor cores (one H100: the GN 1.32x, DIPN 1.18x; docs/benchmarks.md; held-out numbers in
    # docs/model_card.md)
    nets_dtype: Literal["float32", "bfloat16"] = "float32"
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
    # with "visited": one GN call per search iteration on the new node and its roll-out's states
    # (SearchConfig.batch_scores: the same plans, fewer sequential calls; up to max_depth times
    # the score call's memory, so --no-batch-scores for hundreds of episodes on one GPU)
    batch_scores: bool = True
    # VFT, episodes planning at once: each iteration's guarded calls (a new leaf's expansion, the
    # roll-out picks, the scores) run only for the episodes that need them, gathered into chunks of
    # 1 / dense_parts of the plan batch (SearchConfig.dense_parts; the same plans). 0: every episode
    # computes them and keeps what it needs
    dense_parts: int = 4
    # VFT: a node's K children are proposed (DIPN on K pushes) when the selection first reaches it,
    # not when it is made, and a new node's roll-out starts with a pick (SearchConfig.lazy_expand):
    # the leaves never selected again are never proposed. The roll-outs draw as uniformly among the
    # legal pushes as before, with other random numbers; --no-lazy-expand: children proposed at creation
    lazy_expand: bool = True
    #: plan on the occupied slots only (search/slots.py): the world's slots compacted to the most objects a
    #: case places (VFT's pool has 29 slots, its scenes 3-7 objects): DIPN, imagination and the target's pixel
    #: count work per slot. The same plans up to float rounding and the order push candidates are shuffled
    #: in. vft-oracle always plans on every slot (its search steps the simulator's)
    compact_slots: bool = True
    random_scenes: int = 10  # random-30: number of scenes
    random_objects: int = 30  # random-30: objects per scene
    settle_rounds: int = 1  # settle calls before the first action (random-30 cases come settled)
    candidate_batch: int = 0  # VFT: children predicted per chunk of an expansion (0 = all K at once; bounds memory)
    gn_rotation_batch: int = 0  # GN rotations per pass (0 = all 16 at once; bounds memory)
    #: VFT and one-step: score imagined children with the GN on this square of each rotated frame
    #: around the target (search.models.make_net_fns(gn_window_px=); 0 = whole frames)
    gn_window_px: int = 0
    #: the window's GroupNorm statistics: "cells" (the child's own values in the square's middle with
    #: the root's elsewhere; nets.gn.frame_norm_stats(cells=True)) or "frame" (the root's whole frames)
    gn_window_stats: Literal["frame", "cells"] = "cells"
    #: episodes planned together: 0 = all (vmap), k = lax.map over chunks of k; -1 = 1 on CPU, else as
    #: many as fit half the device's memory by XLA's plan of one episode (search/plan_memory.py)
    plan_batch: int = -1
    #: once at most a quarter of a chunk's episodes still run, plan them in a chunk a quarter the size
    #: (search/plan_memory.TailChunks; one more compile per size, on an accelerator ahead in a background
    #: thread): a chunk costs the same however few of its episodes run (a sweep's grid points are
    #: episodes too)
    tail_chunks: bool = True
    #: which object a successful grasp takes off the table (mjx_clutter.primitives.PrimitiveConfig):
    #: "lifted" (the one raised most: the gripper carries it away) or "highest" (the highest raised
    #: object, as DIPN's and VPG's simulations teleport it: a rider on the grasped object is taken
    #: and the grasped object falls back). On random-30 the two differ by one episode in 30
    #: (docs/results.md); a retrieval counts the slot taken, so keep "lifted" there
    grasp_removal: Literal["lifted", "highest"] = "lifted"
    #: the fingers shut over this many physics steps (mjx_clutter.primitives.PrimitiveConfig): 20
    #: closes them at up to about 0.6 m/s; 0 slams them shut (every row before 2026-12-24)
    grasp_close_ramp_steps: int = PrimitiveConfig.grasp_close_ramp_steps
    #: after each action the scene settles for at most this many physics steps (200: 1 s), until every
    #: object is slower than 5 mm/s (PrimitiveConfig.settle_max_steps); 60 in every row before 2026-12-24 (late)
    settle_max_steps: int = PrimitiveConfig.settle_max_steps
    #: the table's rolling friction, m (mjx_clutter.world.PhysicsConfig; VFT's objects: 0.001), so a toppled
    #: cylinder rolls to a stop; 0 (none) in every row before 2026-12-24 (late)
    rolling_friction_m: float = PhysicsConfig.rolling_friction_m
    termination: TerminationConfig = TerminationConfig()
    # no retry of a grasp that failed on a scene it did not change (search/grasp_memory.py)
    grasp_memory: GraspMemoryConfig = GraspMemoryConfig()
    # after this many pushes in a row the planner's best grasp replaces a further push (0 = no limit;
    # -1 = auto: 1 for clutter removal, none for retrieval)
    push_streak_limit: int = -1
    sweep: SweepConfig = SweepConfig()  # a grid over planner settings, one table row per point
    strips: bool = True  # image strip for the first run of each case
    videos: bool = True  # MP4 for the first run of each case
    preset: str = "none"  # none | demo (see evaluate.py)
    quiet: bool = False  # no progress output
    # run only the episodes an interrupted evaluation in --out left running (same flags), then
    # write the whole results as if it had never stopped (search/evaluation_resume.py)
    resume: bool = False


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


def default_pool(scene_set: str) -> str:
    if scene_set.startswith("vft"):
        return "vft"
    if scene_set in NAMED_SETS:
        return "dipn"
    return "auto"


def _load_file(world: World, path: str, target_line: int | None) -> Scene:
    if target_line is None:
        return scenes.load_scene(world, path)
    objects, _ = scenes.parse_scene_file(path)
    target = next((i for i, o in enumerate(objects) if o["index"] == target_line), -1)
    return scenes.scene_from_objects(world, objects, target, where=path)


def eval_physics(cfg: EvalConfig) -> PhysicsConfig:
    """The simulator settings an evaluation runs with: the defaults but for its own flags."""
    return PhysicsConfig(rolling_friction_m=cfg.rolling_friction_m)


def load_cases(cfg: EvalConfig) -> tuple[World, list[Case]]:
    """The world (pool) and the cases of ``cfg.scenes`` (clear errors for bad names / files)."""
    name = cfg.scenes
    pool = cfg.pool if cfg.pool != "auto" else default_pool(name)
    if name == "random-30":
        world = make_world(pool, eval_physics(cfg))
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
                                [np.random.default_rng([cfg.seed, 1_000_003, i]) for i in range(n)])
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
    last_err: Exception | None = None
    for p in pools:
        world = make_world(p, eval_physics(cfg))
        try:
            loaded = [_load_file(world, f, targets.get(f)) for f in files]
        except scenes.SceneFileError as e:  # the file itself is bad: no pool would help
            raise ValueError(f"--scenes {name!r}: {e}") from None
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
        raise ValueError(f"--planner {name} needs a target; use --task retrieval or "
                         "planner dipn / grasp-only / random-push")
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
    from nets.gn import FingerCheck, GNConfig, init_gn, with_twin_mean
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
    gn_cfg = with_twin_mean(gn_cfg, cfg.gn_twin_mean)
    if gn_cfg.twin_mean:  # recorded when on only: runs written before the option still resume
        desc["gn_twin_mean"] = True
    if "dipn" in dirs:
        dipn_params, dipn_cfg = restore_checkpoint(dirs["dipn"])
        desc["dipn"] = dirs["dipn"]
    else:
        dipn_params, desc["dipn"] = init_dipn(k2, dipn_cfg, world.num_slots), f"random ({cfg.net_size})"
    if cfg.nets_dtype != "float32":  # recorded when not float32 only: earlier runs still resume
        gn_cfg, dipn_cfg = (dataclasses.replace(c, dtype=cfg.nets_dtype) for c in (gn_cfg, dipn_cfg))
        desc["nets_dtype"] = cfg.nets_dtype
    finger = FingerCheck(min_held_m=cfg.empty_jaws_m) if check else None
    if cfg.gn_window_px:  # recorded when set only: earlier runs still resume
        desc["gn_window_px"] = cfg.gn_window_px
        desc["gn_window_stats"] = cfg.gn_window_stats
    fns = make_net_fns(gn_cfg, dipn_cfg, finger_check=finger, one_object=one,
                       gn_rotation_batch=cfg.gn_rotation_batch or None, gn_window_px=cfg.gn_window_px or None,
                       gn_window_stats=cfg.gn_window_stats)
    return fns, NetParams(gn=gn_params, dipn=dipn_params), desc


# --------------------------------------------------------------------------------------------
# planners and hyperparameters
# --------------------------------------------------------------------------------------------


def build_planner(name: str, nets, num_candidates: int, search_config: SearchConfig, task: str,
                  world: World | None = None, candidate_batch: int = 0, grasp_memory: bool = False):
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
# summaries
# --------------------------------------------------------------------------------------------


def _subset(status: EpisodeStatus, m: np.ndarray) -> EpisodeStatus:
    return EpisodeStatus(**{f.name: getattr(status, f.name)[m] for f in dataclasses.fields(EpisodeStatus)})


def summarise(res: BatchResult, cases: list[Case], task: str, grid: int) -> tuple[dict, dict]:
    """(per-case metrics, total metrics) of grid point ``grid``; of an interrupted run, over the
    episodes that had ended (``trials`` counts them)."""
    per_case = {}
    g = res.grid_index == grid
    if res.interrupted:
        g = g & res.status.done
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


# least allowed value of each integer setting ("--flag": least)
_INT_FLOORS = {"runs": 1, "cases": 0, "num_candidates": 1, "iterations": 1, "max_depth": 1,
               "rollout_candidates": 0, "dense_parts": 0, "random_scenes": 1, "random_objects": 1, "settle_rounds": 0,
               "candidate_batch": 0, "gn_rotation_batch": 0, "gn_window_px": 0, "plan_batch": -1, "stub_rotations": 1,
               "settle_max_steps": PrimitiveConfig.settle_chunk_steps}


def check_eval_config(cfg: EvalConfig) -> None:
    """Refuse settings no evaluation can run with (ValueError naming the flag), before any work."""
    for name, least in _INT_FLOORS.items():
        v = getattr(cfg, name)
        if v < least:
            raise ValueError(f"--{name.replace('_', '-')} must be >= {least}, got {v}")
    for name in ("iterations", "num_candidates", "max_depth"):
        bad = [v for v in getattr(cfg.sweep, name) if v < 1]
        if bad:
            raise ValueError(f"--sweep.{name.replace('_', '-')} values must be >= 1, got {bad}")
    close = PrimitiveConfig.grasp_close_steps
    if not 0 <= cfg.grasp_close_ramp_steps <= close:
        raise ValueError(f"--grasp-close-ramp-steps must lie in [0, {close}] (the close phase's steps), "
                         f"got {cfg.grasp_close_ramp_steps}")
    if not cfg.rolling_friction_m >= 0:
        raise ValueError(f"--rolling-friction-m must be >= 0, got {cfg.rolling_friction_m}")
    if cfg.jitter_m < 0 or cfg.jitter_rad < 0:
        raise ValueError(f"--jitter-m and --jitter-rad must be >= 0, got {cfg.jitter_m}, {cfg.jitter_rad}")


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[threading.Event]:
    """SIGTERM (``timeout``, a batch scheduler) raises KeyboardInterrupt while the episodes run, as
    Ctrl-C does, so an evaluation that is stopped still writes the episodes that had ended.

    Yields an Event set by the signal: Python drops an exception raised where it cannot propagate
    (a garbage-collector callback, such as jax's, a ``__del__``), so ``run_batch(stop=)`` checks the
    Event between steps and raises the interrupt again there (one H200, 2026-12-24: a SIGTERM that
    landed in jax's gc callback was lost, and ``timeout``'s SIGKILL 30 s later lost the 63 of 66
    episodes that had ended)."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def raise_interrupt(signum, frame):
        stop.set()
        raise KeyboardInterrupt(f"signal {signum}")

    old = signal.signal(signal.SIGTERM, raise_interrupt)
    try:
        yield stop
    finally:
        signal.signal(signal.SIGTERM, old)


def evaluate(cfg: EvalConfig, log: Callable[[str], None] = print) -> dict:
    """Run the evaluation of ``cfg``; writes results.json, results.md, strips/ and videos/ under
    ``cfg.out`` and returns the results dict.

    Interrupted while the episodes run (Ctrl-C or SIGTERM), it drops the step in progress and
    writes what it has: ``results["interrupted"]`` says at which step and how many episodes had
    ended; the metrics are over those episodes (the shorter ones: read them as partial), the others
    are listed with end_reason "running", and grid points of a static sweep not yet begun are left
    out. An interrupt while the first grid point loads or settles writes nothing. ``cfg.resume``
    then runs only the episodes left running (``search.evaluation_resume``).
    """
    t_start = time.perf_counter()
    check_eval_config(cfg)
    world, cases = load_cases(cfg)
    task = resolve_task(cfg, cases)
    # resolved here too, so a bad value fails before the nets load and results.json records the limit used
    cfg = dataclasses.replace(cfg, push_streak_limit=resolve_push_streak_limit(cfg.push_streak_limit, task))
    engine = make_engine(cfg.engine, world, PrimitiveConfig(grasp_removal=cfg.grasp_removal,
                                                                grasp_close_ramp_steps=cfg.grasp_close_ramp_steps,
                                                                settle_max_steps=cfg.settle_max_steps))
    nets, params, net_desc = load_nets(cfg, world, task)
    points, statics = traced_grid(cfg.sweep), static_grid(cfg.sweep)
    prior = None
    if cfg.resume:
        prior = evaluation_resume.load_interrupted(cfg.out, dataclasses.asdict(cfg), net_desc,
                                                   defaults=dataclasses.asdict(EvalConfig()))
    todo = None
    if prior is not None:
        if prior.complete:
            log(f"--resume: {prior.path} is complete; nothing to run")
            return prior.results
        if len(points) > 1 or len(statics) > 1:  # sweep rows hold no per-episode records
            raise ValueError("--resume: only single-setting evaluations resume (no --sweep.*)")
        todo = evaluation_resume.episodes_to_run(prior, cases, cfg.runs)
        if not cfg.quiet:
            log(f"--resume: {len(prior.ended)} episodes had ended in {prior.path}; running the other {len(todo)}")
    memory = (cfg.grasp_memory, grasp_rotations(nets, params, world, cases)) if cfg.grasp_memory.on else None
    rows, first, cut = [], None, None
    for si, static in enumerate(statics):
        planner = resolve_planner(static.get("planner", cfg.planner), task)
        score = cfg.score_children
        if score == "auto":
            score = "visited" if cfg.rollout == "random" else "all"
        depth = static.get("max_depth", cfg.max_depth)
        m = cfg.rollout_candidates if score == "visited" else 0
        search_cfg = SearchConfig(num_iterations=static.get("iterations", cfg.iterations), max_depth=depth,
                                  rollout=cfg.rollout, score_children=score, rollout_candidates=m,
                                  batch_scores=cfg.batch_scores and score == "visited",
                                  dense_parts=cfg.dense_parts,
                                  lazy_expand=cfg.lazy_expand and m > 0 and depth >= 2)  # where it applies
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
            p_axis = MemoryParams(inner=p_axis, avoid=0, q_cap=0)
        if not cfg.quiet:
            log(f"{planner} on {len(cases)} cases x {cfg.runs} runs x {len(points)} grid points, task {task}, "
                f"engine {cfg.engine}, nets {net_desc}")
        try:
            with _sigterm_as_interrupt() as stop:
                res = None if todo is not None and not len(todo) else run_batch(
                    world, engine, cases, task, plan_fn, params, p_axis, hp, len(points), cfg,
                    record=first is None and (cfg.strips or cfg.videos), log=log, oracle=planner == "vft-oracle",
                    memory=memory, foresight_fn=make_foresight_fn(nets), episodes=todo, stop=stop)
        except KeyboardInterrupt:  # while loading or settling: this grid point has nothing to write
            if first is None:
                raise
            cut = dict(static, planner=planner, at_step=0, episodes=0, ended=0, grid_points_not_run=len(statics) - si)
            log(f"interrupted before {planner} {static or ''} began: writing the grid points done")
            break
        if prior is not None:
            res = evaluation_resume.merge(res, todo, prior, cases, cfg.runs)
        for gi, pt in enumerate(points):
            per_case, total = summarise(res, cases, task, gi)
            rows.append(dict(params=dict(static, **pt), planner=planner, cases=per_case, total=total,
                             compile_s=res.compile_s, plan_wall_s=res.plan_wall_s,
                             physics_wall_s=res.physics_wall_s, steps=res.steps))
        if first is None:
            first = (res, planner)
        if res.interrupted:
            cut = dict(static, planner=planner, at_step=res.steps, episodes=int(res.status.done.size),
                       ended=int(res.status.done.sum()), grid_points_not_run=len(statics) - si - 1)
            break
    res0, planner0 = first
    method = PAPER_METHOD.get(planner0)
    paper = PAPER.get(cfg.scenes) if PAPER.get(cfg.scenes, {}).get("task") == task else None
    g0 = res0.grid_index == 0
    episodes = [dict(case=cases[int(res0.case_index[i])].name, run=int(res0.run_index[i]),
                     grid=int(res0.grid_index[i]), num_objects=int(res0.num_objects[i]),
                     actions=int(res0.status.actions[i]), grasps=int(res0.status.grasps[i]),
                     grasp_successes=int(res0.status.grasp_successes[i]), pushes=int(res0.status.pushes[i]),
                     retrieved=bool(res0.status.retrieved[i]), end_reason=END_REASONS[int(res0.status.end_reason[i])],
                     plan_s=float(res0.plan_s[i]), decisions=int(res0.decisions[i]),
                     left_in_workspace=int(res0.left_in_workspace[i]),
                     left_outside_workspace=int(res0.left_outside_workspace[i]),
                     left_workspace_after=[list(x) for x in res0.lost_at[i]],
                     log=res0.step_log[i])
                for i in range(len(g0))]
    results = dict(
        task=task, planner=planner0, engine=cfg.engine, grasp_removal=cfg.grasp_removal, scenes=cfg.scenes,
        pool=cfg.pool if cfg.pool != "auto" else default_pool(cfg.scenes),
        nets=net_desc, seeds=dict(seed=cfg.seed, rule="episode (case c, run r): fold_in(fold_in(key(seed), c), r)"),
        cases=rows[0]["cases"], total=rows[0]["total"],
        paper=dict(paper, compare_with=method if method in paper["rows"] else None) if paper else None,
        sweep=rows if len(rows) > 1 else [],
        episodes=episodes,
        interrupted=dict(cut, note="stopped by an interrupt: the metrics of this setting are over the "
                                  "episodes that had ended (the shorter ones), the others have end_reason "
                                  "'running'") if cut else None,
        resumed=dict(ended_before=len(prior.ended), ran_now=len(todo),
                     note=RESUMED_NOTE) if prior is not None else None,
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


RESUMED_NOTE = ("the episodes and task metrics are those of an uninterrupted run, but planning s per decision "
                "mixes the two runs, whose episodes were planned in batches of different sizes")


def results_markdown(results: dict, rows: list[dict], cases: list[Case]) -> str:
    removal = f", grasp removal {results['grasp_removal']}" if results.get("grasp_removal") else ""
    out = [f"# {results['planner']} on {results['scenes']} ({results['task']}, engine {results['engine']}{removal}, "
           f"nets {results['nets']})", ""]
    if results.get("interrupted"):
        it = results["interrupted"]
        where = ", ".join(f"{k}={v}" for k, v in it.items()
                          if k not in ("at_step", "episodes", "ended", "note", "grid_points_not_run"))
        left = it.get("grid_points_not_run", 0)
        out += [f"**Interrupted at step {it['at_step']} ({where}): the metrics are over the {it['ended']} of "
                f"{it['episodes']} episodes that had ended, the shorter ones, so read them as partial"
                + (f"; {left} later sweep settings were not run" if left else "") + ".**", ""]
    if len(rows) > 1:
        out += ["## Sweep (totals)", "",
                markdown_table([(", ".join(f"{k}={v}" for k, v in r["params"].items()) or "base", r["total"])
                                for r in rows]), ""]
    out += ["## Per case" + (" (first grid point)" if len(rows) > 1 else ""), "",
            markdown_table([(c, m) for c, m in results["cases"].items()]), ""]
    out += ["## Total", "", markdown_table([("ours: " + results["planner"], results["total"])]
                                           + paper_rows(results["scenes"], results["task"])), ""]
    if results["paper"]:
        compare = results["paper"]["compare_with"]
        out.append(f"Paper numbers: {results['paper']['source']}; "
                   + (f"compare with {compare}." if compare else f"the papers report no {results['planner']} row."))
    out.append(f"End reasons: {results['total'].get('end_reasons')}")
    ended = [e for e in results["episodes"] if e["grid"] == 0 and e["end_reason"] != "running"]
    first = " (first grid point)" if len(rows) > 1 else ""
    by_q = grasps_by_q_markdown(ended)
    if by_q:
        out += ["", "## Grasps by the planner's Q" + first, "", by_q, ""]
    gap = imagined_vs_real(ended)
    if gap:
        out += [f"After {gap['pushes']} pushes{first}, the planner's Q was {gap['imagined_q']:.3f} on average on the "
                f"image it imagined and {gap['real_q']:.3f} on the real observation after the push (lower after "
                f"{gap['real_below_imagined']:.0%} of them).", ""]
    if results.get("resumed"):
        r = results["resumed"]
        out.append(f"Resumed: {r['ended_before']} episodes ended in an earlier run, {r['ran_now']} ran in this one; "
                   + RESUMED_NOTE + ".")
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
