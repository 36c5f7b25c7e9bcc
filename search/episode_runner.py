"""Batched episodes: every case x run x grid point stepped at once, planner and physics in turn.

``run_batch`` is the loop under ``search.evaluation.evaluate``. Each step, every episode that is
still running observes, the planner decides for all of them in ONE jitted call (vmapped over
episodes, and over the hyperparameter grid), and the chosen primitive is executed:

* C engine (``cpu``): each primitive runs only on the sub-batch of running episodes that chose it.
* MJX engine (``mjx``): push and grasp both run on the full batch (fixed shapes, one compile each)
  and each episode keeps the outcome of the primitive it chose; finished episodes keep their state.

Runs of one case differ by the planner key and an initial-pose jitter applied before settling
(``jitter_scene``). Keys: episode (case c, run r) uses ``fold_in(fold_in(key(seed), c), r)``
split into (jitter, planner); step t uses ``fold_in(planner_key, t)``; every grid point of a
sweep reuses the same episode keys (common random numbers). Termination and metrics:
``search.episode_metrics``.
"""

from __future__ import annotations

import dataclasses
import functools
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from mjx_clutter import geometry, render
from mjx_clutter.primitives import PrimitiveConfig
from mjx_clutter.state import Scene, SimState, scene_to_state
from mjx_clutter.types import Obs, PushAction
from mjx_clutter.world import World
from search import plan_memory
from search.episode_metrics import EpisodeStatus, action_cap, push_changed, update_status
from search.grasp_memory import GraspMemoryConfig, MemoryParams, update_avoid, update_q_cap
from search.plan_memory import compile_plan, describe, explain_oom
from search.planners import GRASP, PUSH, PlannerHParams
from search.slots import with_compact_slots

if TYPE_CHECKING:
    from search.evaluation import EvalConfig


@dataclasses.dataclass
class Case:
    """One benchmark case (or random drop): its scene, object count and whether it has a target."""

    name: str
    source: str  # file path or "random-30:<i>"
    scene: Scene
    num_objects: int
    has_target: bool


# --------------------------------------------------------------------------------------------
# engines
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Engine:
    name: str
    push: Callable
    grasp: Callable
    settle: Callable


def make_engine(name: str, world: World, cfg: PrimitiveConfig = PrimitiveConfig()) -> Engine:
    """The episodes' physics: "cpu" (MuJoCo C on the CPU cores) or "mjx", with primitives ``cfg``."""
    if name == "cpu":
        from mjx_clutter.sim_cpu import CpuBackend

        cpu = CpuBackend(world, cfg)
        return Engine("cpu", cpu.push, cpu.grasp, cpu.settle)
    if name == "mjx":
        from mjx_clutter import sim

        p, g, s = sim.batched(world, cfg)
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


def drop_one_by_one(world: World, engine: Engine, state: SimState, rngs: list[np.random.Generator], *,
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

    rngs: one generator per scene (its drop order and re-drops), so a scene comes out the same
    whichever scenes are settled beside it (the C engine settles each scene on its own).
    """
    from mjx_clutter import sim

    st = jax.tree.map(np.array, state)
    if len(rngs) != len(st.active):
        raise ValueError(f"drop_one_by_one: {len(rngs)} generators for {len(st.active)} scenes")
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

    def settle_placed(st, placed_st, where):
        """The scenes where something was placed, settled; the others as they were."""
        new = jax.tree.map(np.array, engine.settle(placed_st))
        moved = where.any(1)
        return jax.tree.map(lambda a, b: np.where(moved.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), new, st)

    # everything parked, then dropped in a random order
    qpos = np.array(st.qpos)
    qpos[:, : 7 * o] = np.tile(park.reshape(-1), (len(qpos), 1))
    st = st.replace(qpos=qpos.astype(np.float32), active=np.zeros_like(goal))
    orders = [rng.permutation(np.flatnonzero(g)) for rng, g in zip(rngs, goal)]
    for t in range(max(len(x) for x in orders)):
        where = np.zeros_like(goal)
        for b, order in enumerate(orders):
            if t < len(order):
                where[b, order[t]] = True
        st = settle_placed(st, place(st, where, q_drop[..., :2], q_drop[..., 3:]), where)

    def outside(st):
        q = st.slot_qpos()
        return np.asarray(st.active) & ~np.asarray(geometry.in_workspace(np.asarray(q[..., :2]), margin_m))

    for _ in range(redrops):
        out = outside(st)
        if not out.any():
            break
        xy, yaw = np.zeros((len(goal), o, 2)), np.zeros((len(goal), o))
        for b in np.flatnonzero(out.any(1)):  # drawn for the scenes with objects out only
            xy[b] = rngs[b].uniform([geometry.X_MIN + shrink_m, geometry.Y_MIN + shrink_m],
                                    [geometry.X_MAX - shrink_m, geometry.Y_MAX - shrink_m], size=(o, 2))
            yaw[b] = rngs[b].uniform(-np.pi, np.pi, size=o)
        quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], -1)  # float64 (w, x, y, z)
        st = settle_placed(st, place(st, out, xy, quat), out)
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


# --------------------------------------------------------------------------------------------
# episodes
# --------------------------------------------------------------------------------------------


def resolve_push_streak_limit(limit: int, task: str) -> int:
    """--push-streak-limit: -1 (auto) is 1 for clutter removal and 0 (none) for retrieval.

    In DIPN hard new-00 (a cube nested in two interlocked concave blocks) DIPN predicts that a
    push parts the blocks, they turn together instead, and DIPN+GN pushes until the action cap.
    With the shipped nets and 32 push candidates, a limit of 1 empties that table in 8 runs of 10
    and a limit of 3 in 3; the other nine DIPN hard cases play the same either way, and VPG hard
    all but one episode of 22 (docs/results.md)."""
    if limit < -1:
        raise ValueError(f"--push-streak-limit must be >= 0, or -1 for auto; got {limit}")
    if limit == -1:
        return 1 if task == "removal" else 0
    return limit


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


def outside_workspace(state: SimState) -> np.ndarray:
    """[B] objects on the table whose centre lies outside the workspace (the camera's view)."""
    active = np.asarray(state.active)
    return (active & ~np.asarray(geometry.in_workspace(state.slot_qpos()[..., :2]))).sum(1)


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
    # objects still on the table at the end: [B] inside the workspace / outside it (a removal episode
    # that ends on an empty workspace with fewer successful grasps than objects lost the others there)
    left_in_workspace: np.ndarray | None = None
    left_outside_workspace: np.ndarray | None = None
    # per episode, the (action index, "push" | "grasp") of every action after which one more object
    # lay outside the workspace
    lost_at: list | None = None
    # True when a KeyboardInterrupt (Ctrl-C; evaluate() turns SIGTERM into one) stopped the step
    # loop: the episodes with ``status.done`` False were still running
    interrupted: bool = False
    # per episode, one dict per action (``step_record``): what was done, the planner's Q at the real
    # observation, and what came of it
    step_log: list | None = None


def step_record(kind: int, q: float, success: bool, changed: bool, value: float | None = None,
                imagined_q: float | None = None, merged: bool | None = None) -> dict:
    """One action of an episode's log: kind "push" | "grasp"; q, the planner's (target) grasp Q
    at the observation it acted on; success (grasps: an object was lifted; pushes: None); changed,
    whether any object moved; value, the search's best return for a searched push; imagined_q, the
    planner's Q on the image it imagined after the push it made (VFT: the executed root child's
    reward, or its merged grandchild's; one-step: that push's outcome); merged, whether a VFT push
    was the chosen child and its consecutive grandchild as one. None where the planner has none."""
    grasp = kind != PUSH
    r4 = lambda x: None if x is None else round(float(x), 4)
    push_only = lambda x, f: None if grasp or x is None else f(x)
    return dict(kind="grasp" if grasp else "push", q=r4(q), success=bool(success) if grasp else None,
                changed=bool(changed), value=push_only(value, r4), imagined_q=push_only(imagined_q, r4),
                merged=push_only(merged, bool))


def episode_pairs(n_cases: int, runs: int) -> tuple[np.ndarray, np.ndarray]:
    """(case index, run index) [n_cases * runs] of every episode, case-major: the order of a batch's
    episodes, of ``run_batch(episodes=...)``'s indices and of results.json's records."""
    return np.repeat(np.arange(n_cases), runs), np.tile(np.arange(runs), n_cases)


def per_episode(fn: Callable) -> Callable:
    """``fn`` over a leading episode axis of every argument, jitted: ``lax.map`` on a CPU, so each
    episode gets the numbers it gets alone, ``vmap`` elsewhere. XLA's CPU code for a vmapped batch
    rounds differently with the batch size (depth maps of random-30 scenes up to 4e-6 m apart
    between a batch of 10 and of 1), and a GN threshold or argmax can turn that into another
    action; one episode after another costs the CPU renderer about a third more time."""
    if jax.default_backend() == "cpu":
        return jax.jit(lambda *xs: jax.lax.map(lambda x: fn(*x), xs))
    return jax.jit(jax.vmap(fn))


def run_batch(world: World, engine: Engine, cases: list[Case], task: str, plan_fn, params, params_axis,
              hparams: PlannerHParams, num_grid: int, cfg: EvalConfig, record: bool = True,
              log: Callable[[str], None] = print, oracle: bool = False,
              memory: tuple[GraspMemoryConfig, int] | None = None,
              foresight_fn: Callable | None = None, episodes: np.ndarray | None = None,
              stop: threading.Event | None = None) -> BatchResult:
    """All cases x runs x grid points as one batch; ``hparams`` has a leading [num_grid] axis.
    ``episodes``: indices into the case-major list of (case, run) pairs to run alone (None = all);
    an episode's seeds depend only on its (case, run), so it plays out as in the full batch (on a
    CPU bit for bit: ``per_episode`` renders and the plan batch 1 plans each episode on its own).

    ``params_axis``: vmap in_axes of the planner's params over episodes (None = shared).
    oracle: the planner takes ``OracleParams`` (each episode's current state as the search
    root); memory: (its config, the GN's rotations R): the planner takes ``MemoryParams`` with
    each episode's failed-grasp memory. foresight_fn(obs, delta [F, O, 3], active [F, O]) ->
    colour [F, H, W, 3]: pictures ``out.info["foresight"]`` (the planners that report it) in the
    recorded episodes' push steps. stop: once set (``evaluation._sigterm_as_interrupt``), the step
    loop raises KeyboardInterrupt at its next check (before the plan, before the physics), as if
    the signal's own exception had arrived there.
    """
    case_idx, run_idx = episode_pairs(len(cases), cfg.runs)
    if episodes is not None:
        case_idx, run_idx = case_idx[episodes], run_idx[episodes]
    e = len(case_idx)
    b = num_grid * e
    root = jax.random.key(cfg.seed)
    ep_keys = jnp.stack([jax.random.fold_in(jax.random.fold_in(root, int(c)), int(r))
                         for c, r in zip(case_idx, run_idx)])
    k_jit, k_plan = jax.vmap(lambda k: tuple(jax.random.split(k)))(ep_keys)
    scene_b = jax.tree.map(lambda *x: jnp.stack(x), *[cases[c].scene for c in case_idx])
    scene_b = per_episode(functools.partial(jitter_scene, jitter_m=cfg.jitter_m,
                                            jitter_rad=cfg.jitter_rad))(k_jit, scene_b)
    state = per_episode(lambda s: scene_to_state(world, s))(scene_b)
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

    if cfg.compact_slots and not oracle:  # every case's objects, so a resumed subset plans as the batch did
        used = max(1, max(int(np.asarray(c.scene.active).sum()) for c in cases))
        plan_fn = with_compact_slots(plan_fn, used)
        if not cfg.quiet and used < world.num_slots:
            log(f"planning on {used} of the pool's {world.num_slots} slots (the most objects a case places)")
    observe = per_episode(lambda s: render.observe(world, s))
    # the grid points are folded into the episode axis: B = G x E episodes (grid-major), each with
    # its grid point's hyperparameters, so a sweep's finished episodes are skipped like any others
    # (a vmap over the grid would turn the chunks' skip into a select: every episode every step)
    in_axes = (params_axis, 0, 0, 0, 0, 0, 0, 0)
    hparams_b = jax.tree.map(lambda x: jnp.repeat(jnp.asarray(x), e, axis=0), hparams)
    # episodes planned one after another (plan batch 1): a bar over each step's running episodes
    bar = StepBar(enabled=not cfg.quiet)

    def build(plan_batch: int):
        tick = bar.tick if bar.enabled and plan_batch == 1 else None
        return jax.jit(over_episodes(plan_fn, in_axes, plan_batch, tick))

    status = EpisodeStatus.start(b)
    outside = outside_workspace(state)
    lost_at = [[] for _ in range(b)]
    step_log = [[] for _ in range(b)]
    streak_limit = resolve_push_streak_limit(cfg.push_streak_limit, task)
    push_streak = np.zeros(b, np.int64)  # pushes in a row, per episode
    prev_push = PushAction.make(np.zeros((b, 2), np.float32), np.zeros(b, np.float32))
    prev_valid = np.zeros(b, bool)
    plan_s, decisions = np.zeros(b), np.zeros(b, np.int64)
    kinds = np.full((b, t_max), -1, np.int32)
    recorded = [i for i in range(e) if run_idx[i] == 0] if record else []
    media = {i: dict(frames=[], steps=[]) for i in recorded}
    rec_rows = jnp.asarray(recorded, jnp.int32)  # recorded episodes are grid point 0's: flat index = row
    obs = observe(state)
    avoid = jnp.zeros((b, memory[1]) + tuple(obs.depth.shape[1:]), bool) if memory else None  # on the device
    q_cap = np.full(b, -np.inf, np.float32)  # GraspMemoryConfig.q_cap: stays -inf unless on
    for i in recorded:
        media[i]["frames"].append(np.asarray(obs.colour[i]))
    compile_s, plan_wall = 0.0, 0.0
    tails: plan_memory.TailChunks | None = None  # the compiled decisions by chunk size
    t, interrupted = 0, False
    for t in range(t_max):
        try:
            _raise_if_stopped(stop)
            acting = ~status.done
            if not acting.any():
                break
            keys = jax.vmap(jax.random.fold_in, (0, None))(k_plan, t)
            p = params_fn_root(params, state) if oracle else params
            if memory:
                p = MemoryParams(inner=p, avoid=avoid, q_cap=jnp.asarray(q_cap))
            args = (p, keys, obs, jnp.asarray(state.active), jnp.asarray(target), hparams_b,
                    jax.tree.map(jnp.asarray, prev_push), jnp.asarray(prev_valid), jnp.asarray(acting))
            if tails is None:  # the plan batch that fits the device (search/plan_memory.py), compiled
                tc = time.perf_counter()
                compiled, fit = compile_plan(build, args, cfg.plan_batch, b)
                compile_s = time.perf_counter() - tc
                bar.enabled = bar.enabled and fit.plan_batch == 1
                if not cfg.quiet and fit.episode_bytes:
                    log(describe(fit, b))
                full = min(fit.plan_batch, b) if fit.plan_batch > 0 else b
                tails = plan_memory.TailChunks(build, full, compiled, ahead=compile_tails_ahead())
                if cfg.tail_chunks:
                    tails.start(args, b)
                size = full
            before = size
            size, plan_call, dt = tails.get(int(acting.sum()), args, b) if cfg.tail_chunks else (full, compiled, 0.0)
            compile_s += dt
            if size != before and not cfg.quiet:  # few episodes left: a smaller chunk
                when = f"compiled in {dt:.1f}s" if dt else f"compiled ahead in {tails.background_s[size]:.1f}s"
                log(f"{int(acting.sum())} running: planning in chunks of {size} from now on ({when})")
            tp = time.perf_counter()
            bar.start(int(acting.sum()), f"step {t + 1}/{t_max}")
            with explain_oom(size, b):
                out = jax.block_until_ready(plan_call(*args))
            bar.close()
            wall = time.perf_counter() - tp
            plan_wall += wall
            plan_s[acting] += wall / acting.sum()
            decisions[acting] += 1
            kind = np.asarray(out.kind).astype(np.int32)
            if streak_limit > 0:  # a long streak of pushes ends in the planner's best grasp
                kind = np.where(acting & (kind == PUSH) & (push_streak >= streak_limit), GRASP, kind)
            push_a = jax.tree.map(np.asarray, out.push)
            grasp_a = jax.tree.map(np.asarray, out.grasp)
            _raise_if_stopped(stop)
            poses_before = np.asarray(state.poses())
            active_before = np.asarray(state.active)
            obs_plan = obs
            tp = time.perf_counter()
            state, success, slot = execute(engine, state, kind, acting, push_a, grasp_a)
            physics_s += time.perf_counter() - tp
            outside_now = outside_workspace(state)
            for i in np.flatnonzero(acting & (outside_now > outside)):
                what = (int(status.actions[i]), "push" if kind[i] == PUSH else "grasp")
                lost_at[i] += [what] * int(outside_now[i] - outside[i])
            outside = outside_now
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
            pics = ({k: jax.tree.map(lambda x: np.asarray(x[rec_rows]), out.info[k])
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
                            foresight_fn, jax.tree.map(lambda x: x[i], obs_plan),
                            {k: v[j] for k, v in pics["foresight"].items()})
                    if "tree" in pics and bool(pics["searched"][j]):
                        m["steps"][-1]["tree"] = {k: v[j] for k, v in pics["tree"].items()}
                    m["frames"].append(np.asarray(obs.colour[i]))
            if memory:
                failed_unchanged = acting & (kind == GRASP) & ~success & ~changed
                avoid = update_avoid(avoid, failed_unchanged, acting & ~failed_unchanged,
                                     np.asarray(grasp_a.xy_m), np.asarray(grasp_a.angle_rad), memory[0])
            # what the planner reports of each decision (the keys it has), to the host in one transfer
            q_now, said = jax.device_get((out.q, {k: out.info[k] for k in ("value", "searched", "imagined_q", "merged")
                                                  if k in out.info}))
            if memory and memory[0].q_cap:
                q_cap = update_q_cap(q_cap, failed_unchanged, acting & ~failed_unchanged, q_now)
            for i in np.flatnonzero(acting):
                at = {k: v[i] for k, v in said.items()}
                step_log[i].append(step_record(int(kind[i]), q_now[i], success[i], changed[i],
                                               value=at.get("value") if at.get("searched", True) else None,
                                               imagined_q=at.get("imagined_q"), merged=at.get("merged")))
            kinds[acting, t] = kind[acting]
            status = update_status(status, acting, kind, success, grasped_target, changed, goal, lost,
                                   np.asarray(state.ok), cap, cfg.termination)
            pushed_now = acting & (kind == PUSH)
            push_streak = np.where(acting, np.where(pushed_now, push_streak + 1, 0), push_streak)
            prev_push = jax.tree.map(lambda new, old: np.where(pushed_now.reshape((-1,) + (1,) * (np.ndim(new) - 1)),
                                                               new, old),
                                     push_a, prev_push)
            prev_valid = np.where(acting, pushed_now, prev_valid)
            if not cfg.quiet:
                log(f"step {t + 1}/{t_max}: {int(acting.sum())} running, plan {wall:.2f}s"
                    + (f" (compile {compile_s:.1f}s)" if t == 0 else ""))
        except KeyboardInterrupt:
            bar.close()
            # update_status comes last in a step, so a step cut short changes no episode's end: the
            # episodes that had ended keep exactly what they did, the others are still running
            interrupted = True
            for m in media.values():
                del m["steps"][len(m["frames"]) - 1:]
            log(f"interrupted at step {t + 1}/{t_max}: {int(status.done.sum())} of {b} episodes had ended")
            break
    if tails is not None:
        if tails.error is not None and not cfg.quiet:
            log(f"a tail chunk did not compile ahead ({type(tails.error).__name__}): the bigger chunk planned on")
        tails.finish(wait=not interrupted)
    on_table = np.asarray(state.active).sum(1)
    return BatchResult(status, num_objects, np.tile(case_idx, num_grid), np.tile(run_idx, num_grid),
                       np.repeat(np.arange(num_grid), e), plan_s, decisions, kinds[:, : t + 1], media,
                       compile_s, plan_wall, physics_s, t + 1, on_table - outside, outside, lost_at, interrupted,
                       step_log)


def compile_tails_ahead() -> bool:
    """Whether the tail chunks compile in a background thread (``plan_memory.TailChunks``): on an
    accelerator, where the host waits on the device; on a CPU the compile would take the cores the
    episodes plan on."""
    return jax.default_backend() != "cpu"


def _raise_if_stopped(stop: threading.Event | None) -> None:
    """KeyboardInterrupt when ``stop`` is set: a signal whose exception Python dropped (raised in a
    garbage-collector callback) still stops the step loop."""
    if stop is not None and stop.is_set():
        raise KeyboardInterrupt("stop requested (a signal arrived where its exception was dropped)")


class StepBar:
    """A tqdm bar (stderr) over one planning step's running episodes, ticked from inside the
    compiled call; a no-op when not ``enabled``. Closed bars vanish (``leave=False``): the step's
    summary line follows them."""

    def __init__(self, enabled: bool):
        self.enabled, self._bar = enabled, None

    def start(self, total: int, desc: str) -> None:
        if self.enabled:
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=desc, unit="episode", leave=False, dynamic_ncols=True)

    def tick(self) -> None:
        if self._bar is not None:
            self._bar.update(1)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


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


def over_episodes(plan_fn, in_axes: tuple, plan_batch: int, on_episode: Callable[[], None] | None = None):
    """``f(*plan_args, acting [E]) -> decisions [E]``: ``plan_fn`` over the episode axis.

    plan_batch 0: ``vmap`` over all episodes (GPU). plan_batch k: ``lax.map`` over chunks of k, the
    running episodes first, and a chunk with none running skipped (``lax.cond``; finished episodes
    get zeros): a step with few episodes left costs their chunks only. On CPU a vmapped search pays for both sides
    of every data-dependent branch (``lax.cond`` becomes a select) in every episode. ``in_axes``
    entries may be pytree prefixes (the physics oracle's ``OracleParams(nets=None, root=0)``).
    on_episode (plan_batch 1 only): called on the host after each running episode's decision, from
    inside the compiled call (``jax.debug.callback``), e.g. to advance a progress bar.
    """
    if plan_batch <= 0:
        return lambda *args: jax.vmap(plan_fn, in_axes=in_axes)(*args[:-1])

    def mapped(*args):
        args, acting = args[:-1], args[-1]
        xs, rebuild = _split_mapped(args, in_axes)

        if plan_batch > 1:
            return _running_first_chunks(lambda x: plan_fn(*rebuild(x)), xs, acting, plan_batch)

        def decide(x):
            out = plan_fn(*rebuild(x))
            if on_episode is not None:  # after the decision: the callback takes one of its leaves
                jax.debug.callback(lambda _: on_episode(), jax.tree.leaves(out)[0])
            return out

        def one(xa):
            x, act = xa
            out_shape = jax.eval_shape(plan_fn, *rebuild(x))
            idle = lambda: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), out_shape)  # noqa: E731
            return jax.lax.cond(act, lambda: decide(x), idle)

        return jax.lax.map(one, (xs, acting))

    return mapped


def _running_first_chunks(one: Callable, xs: list, acting: jax.Array, k: int):
    """``one(leaves of an episode) -> decision`` over E episodes (``xs``: leaves [E, ...]) in
    ``lax.map`` chunks of k vmapped episodes, running ones first (a stable order, so the result is
    the episodes' own), chunks of finished episodes skipped; [E, ...] in the episodes' order."""
    e = acting.shape[0]
    k = min(k, e)
    n = -(-e // k)
    order = jnp.argsort(~acting, stable=True)
    idx = jnp.concatenate([order, jnp.full((n * k - e,), order[0], order.dtype)])
    act = jnp.concatenate([acting[order], jnp.zeros((n * k - e,), bool)]).reshape(n, k)
    chunks = [x[idx].reshape((n, k) + x.shape[1:]) for x in xs]
    batch = jax.vmap(one)
    out_shape = jax.eval_shape(batch, [c[0] for c in chunks])
    idle = lambda: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), out_shape)  # noqa: E731

    def chunk(xa):
        x, a = xa
        return jax.lax.cond(a.any(), lambda: batch(x), idle)

    out = jax.lax.map(chunk, (chunks, act))
    back = jnp.argsort(order)  # order[back[i]] == i
    return jax.tree.map(lambda y: y.reshape((n * k,) + y.shape[2:])[back], out)


def grasp_rotations(nets, params, world: World, cases: list) -> int:
    """R of the GN maps ``nets`` gives (shape only, nothing runs)."""
    obs = lambda: render.observe(world, scene_to_state(world, cases[0].scene))
    return int(jax.eval_shape(lambda: nets.grasp_q_fn(params, obs())).shape[0])


def params_fn_root(params, state: SimState):
    """Physics-oracle params: the network params plus each episode's current state [B, ...]."""
    from search.episode_oracle import OracleParams

    return OracleParams(nets=params, root=jax.tree.map(jnp.asarray, state))
