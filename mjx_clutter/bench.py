"""Physics benchmark: pushes/s and grasps/s, MJX vs CPU MuJoCo (all cores), in one run.

    python -m mjx_clutter.bench                       # defaults: 10-object scenes, vft-10 pool
    python -m mjx_clutter.bench --batch-sizes 1024 4096 16384 --cpu-batch 2048 --out bench.json

Scenes are random flat drops of ``num_objects`` objects settled by physics; each push is aimed
at a random object's centre from 6 cm away in a random direction, 0.074 m long; each grasp is
at a random object's centre at a random one of the 16 angles, 4 cm below its top. The same
states and actions go to both engines. Compile time is reported apart from throughput.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from mjx_clutter import render, scenes, sim
from mjx_clutter.primitives import PrimitiveConfig
from mjx_clutter.sim_cpu import CpuBackend
from mjx_clutter.state import SimState, scene_to_state
from mjx_clutter.types import GraspAction, PushAction
from mjx_clutter.world import POOLS, PhysicsConfig, make_world


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    pool: str = "vft-10"
    num_objects: int = 10
    batch_sizes: tuple[int, ...] = (64, 256)  # MJX batch sizes; empty = C engine only
    cpu_batch: int = 64
    cpu_threads: int = 0  # 0 = all cores
    repeats: int = 2
    grasps: bool = True
    renders: bool = True
    physics: PhysicsConfig = PhysicsConfig()  # e.g. --physics.mjx-solver CG --physics.broadphase-neighbours 0
    push_speed_m_s: float = 0.1
    seed: int = 0
    out: str = ""  # write the results as JSON here


def settled_scenes(world, key, batch: int, num_objects: int, engine: str = "mjx") -> SimState:
    """[B] states of random flat drops, settled for up to 2 s by MJX or the C engine."""
    drop = PrimitiveConfig(settle_max_steps=400)
    keys = jax.random.split(key, batch)
    make = jax.jit(jax.vmap(lambda k: scene_to_state(world, scenes.random_drop_scene(k, world, num_objects))))
    states = make(keys)
    if engine == "mjx":
        return jax.jit(jax.vmap(lambda s: sim.settle(world, drop, s)))(states)
    cpu = CpuBackend(world, drop)
    out = jax.tree.map(jnp.asarray, cpu.settle(states))
    cpu.close()
    return out


def pushes_at_objects(key, state: SimState, length_m: float = 0.074) -> PushAction:
    """[B] pushes aimed at a random active object's centre from 6 cm away."""
    def one(k, s):
        k1, k2 = jax.random.split(k)
        slot = jax.random.categorical(k1, jnp.where(s.active, 0.0, -jnp.inf))
        angle = jax.random.uniform(k2, (), minval=-math.pi, maxval=math.pi)
        centre = s.poses()[slot, :2]
        start = centre - 0.06 * jnp.stack([jnp.cos(angle), jnp.sin(angle)])
        return PushAction.make(start, angle, length_m)

    return jax.vmap(one)(jax.random.split(key, state.active.shape[0]), state)


def grasps_at_objects(world, key, state: SimState) -> GraspAction:
    def one(k, s):
        k1, k2 = jax.random.split(k)
        slot = jax.random.categorical(k1, jnp.where(s.active, 0.0, -jnp.inf))
        k_rot = jax.random.randint(k2, (), 0, 16)
        q = s.slot_qpos()[slot]
        top = q[2] + jnp.asarray(world.half_height_m)[slot]
        return GraspAction.make(q[:2], k_rot * math.pi / 8, jnp.maximum(top - 0.04, 0.005))

    return jax.vmap(one)(jax.random.split(key, state.active.shape[0]), state)


def time_call(fn, *args, repeats: int):
    """(output, first call s including compilation, best of ``repeats`` later calls s)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return out, first, best


def _take(tree, n):
    return jax.tree.map(lambda x: x[:n], tree)


class PrintedRows(list):
    """Result rows, each printed as ``# <prefix> {json}`` as it lands, so a run cut short still reports."""

    def __init__(self, prefix: str = "row"):
        super().__init__()
        self.prefix = prefix

    def append(self, row: dict) -> None:
        super().append(row)
        print(f"# {self.prefix} " + json.dumps(row), flush=True)


def run(cfg: BenchConfig) -> dict:
    physics = cfg.physics
    world = make_world(POOLS[cfg.pool], physics)
    pcfg = PrimitiveConfig(push_speed_m_s=cfg.push_speed_m_s)
    key = jax.random.key(cfg.seed)
    nmax = max(cfg.batch_sizes + (cfg.cpu_batch,))
    t0 = time.perf_counter()
    states = settled_scenes(world, key, nmax, cfg.num_objects, "mjx" if cfg.batch_sizes else "cpu")
    pushes = pushes_at_objects(jax.random.fold_in(key, 1), states)
    grasps = grasps_at_objects(world, jax.random.fold_in(key, 2), states)
    setup_s = time.perf_counter() - t0
    print(f"# setup (settling {nmax} scenes, compiles included): {setup_s:.1f} s", flush=True)
    rows = PrintedRows()
    push_fn = jax.jit(jax.vmap(lambda s, a: sim.push_counted(world, pcfg, s, a)))
    grasp_fn = sim.batched(world, pcfg)[1]
    obs_fn = jax.jit(jax.vmap(lambda s: render.observe(world, s)))
    mjx_pushed = None  # the largest MJX batch's pushed states, compared with the C engine below
    for b in cfg.batch_sizes:
        (out, steps), first, best = time_call(push_fn, _take(states, b), _take(pushes, b), repeats=cfg.repeats)
        if mjx_pushed is None or b > mjx_pushed.active.shape[0]:
            mjx_pushed = out
        spp = float(np.mean(np.asarray(steps)))
        rows.append(dict(engine="mjx", primitive="push", batch=b, per_s=b / best, steps_per=spp,
                         env_steps_per_s=b * spp / best, compile_s=first - best, ok=float(np.mean(out.ok))))
        if cfg.grasps:
            (gout, succ, _), first, best = time_call(grasp_fn, _take(states, b), _take(grasps, b), repeats=cfg.repeats)
            gsteps = pcfg.grasp_steps() + pcfg.settle_max_steps  # at most (MJX grasps do not count theirs)
            rows.append(dict(engine="mjx", primitive="grasp", batch=b, per_s=b / best, steps_per=gsteps,
                             env_steps_per_s=b * gsteps / best, compile_s=first - best, ok=float(np.mean(gout.ok)),
                             success=float(np.mean(succ))))
        if cfg.renders:
            _, first, best = time_call(obs_fn, _take(states, b), repeats=cfg.repeats)
            rows.append(dict(engine="mjx", primitive="render", batch=b, per_s=b / best, compile_s=first - best))
    cpu = CpuBackend(world, pcfg, nthread=cfg.cpu_threads or None)
    nb = cfg.cpu_batch
    s_np, p_np, g_np = (jax.tree.map(np.asarray, _take(x, nb)) for x in (states, pushes, grasps))
    cpu.push(_take(s_np, 2), _take(p_np, 2))  # warm the schedule compiles
    t0 = time.perf_counter()
    cout = cpu.push(s_np, p_np)
    dt = time.perf_counter() - t0
    spp = pcfg.push_steps(physics.timestep_s) + float(np.mean(cpu.last_settle_steps))  # the settle stops early
    rows.append(dict(engine=f"cpu x{cpu.nthread}", primitive="push", batch=nb, per_s=nb / dt, steps_per=spp,
                     env_steps_per_s=nb * spp / dt, ok=float(np.mean(cout.ok))))
    if cfg.grasps:
        cpu.grasp(_take(s_np, 2), _take(g_np, 2))
        t0 = time.perf_counter()
        gout, succ, _ = cpu.grasp(s_np, g_np)
        dt = time.perf_counter() - t0
        gsteps = pcfg.grasp_steps() + float(np.mean(cpu.last_settle_steps))
        rows.append(dict(engine=f"cpu x{cpu.nthread}", primitive="grasp", batch=nb, per_s=nb / dt, steps_per=gsteps,
                         env_steps_per_s=nb * gsteps / dt, ok=float(np.mean(gout.ok)), success=float(np.mean(succ))))
    cpu.close()
    # Agreement of the two engines on the same pushes: the first min(cpu_batch, largest MJX batch)
    # samples, read from the MJX run above (a push at another batch size would compile again, minutes
    # on a GPU at these sizes).
    dpos = np.zeros(0)
    if mjx_pushed is not None:
        n = min(nb, mjx_pushed.active.shape[0])
        mjx_out, c_out = _take(mjx_pushed, n), _take(cout, n)
        both = np.asarray(mjx_out.ok) & np.asarray(c_out.ok)
        act = np.asarray(states.active[:n]) & both[:, None]
        dpos = np.linalg.norm(np.asarray(mjx_out.poses())[..., :2] - np.asarray(c_out.poses())[..., :2], axis=-1)[act]
    cpu_rate = next(r["per_s"] for r in rows if r["engine"].startswith("cpu") and r["primitive"] == "push")
    best_mjx = max([r["per_s"] for r in rows if r["engine"] == "mjx" and r["primitive"] == "push"] or [math.nan])
    info = dict(
        device=str(jax.devices()[0].device_kind), platform=jax.default_backend(), cpu_count=os.cpu_count(),
        jax=jax.__version__, mujoco=__import__("mujoco").__version__, python=platform.python_version(),
        pool=cfg.pool, slots=world.num_slots, num_objects=cfg.num_objects, physics=dataclasses.asdict(physics),
        setup_s=setup_s, push_speed_m_s=cfg.push_speed_m_s, mjx_over_cpu_push=best_mjx / cpu_rate,
        engines_median_pos_diff_mm=float(np.median(dpos) * 1000) if dpos.size else None,
        engines_p95_pos_diff_mm=float(np.percentile(dpos, 95) * 1000) if dpos.size else None,
    )
    return dict(info=info, rows=list(rows))


def print_table(res: dict) -> None:
    i = res["info"]
    print(f"# {i['device']} ({i['platform']}), {i['cpu_count']} CPU cores; jax {i['jax']}, mujoco {i['mujoco']}")
    p = i["physics"]
    solver = f"{p['mjx_solver'] or p['solver']}-{p['mjx_iterations'] or p['iterations']}"
    print(f"# pool {i['pool']} ({i['slots']} slots), {i['num_objects']} objects, cone {p['cone']}, "
          f"MJX solver {solver} (C engine {p['solver']}-{p['iterations']}), contacts<={p['max_contact_points']}, "
          f"broad phase {p['broadphase_neighbours'] or 'MJX'}, push {i['push_speed_m_s']} m/s")
    print(f"{'engine':>10} {'primitive':>9} {'batch':>7} {'per s':>10} {'steps/each':>10} "
          f"{'env-steps/s':>12} {'compile s':>9} {'ok':>5}")
    for r in res["rows"]:
        print(f"{r['engine']:>10} {r['primitive']:>9} {r['batch']:>7} {r['per_s']:>10.1f} "
              f"{r.get('steps_per', 0):>10.0f} "
              f"{r.get('env_steps_per_s', 0):>12.0f} {r.get('compile_s', 0):>9.1f} {r.get('ok', 1):>5.2f}")
    if i["engines_median_pos_diff_mm"] is not None:
        print(f"# best MJX push rate / CPU push rate: {i['mjx_over_cpu_push']:.2f}x; MJX vs C final positions: "
              f"median {i['engines_median_pos_diff_mm']:.2f} mm, p95 {i['engines_p95_pos_diff_mm']:.2f} mm")


def main(cfg: BenchConfig) -> None:
    res = run(cfg)
    print_table(res)
    if cfg.out:
        with open(cfg.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main(tyro.cli(BenchConfig))
