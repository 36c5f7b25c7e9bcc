"""MJX pushes per second and outcomes at several contact-slot caps (``PhysicsConfig.max_contact_points``).

    python benchmarks/bench_contact_cap.py                           # 32 settled 10-object drops, caps 96 64 48
    python benchmarks/bench_contact_cap.py --data data/push          # the dataset's most crowded recorded pushes
    python benchmarks/bench_contact_cap.py --batch 8192 --caps 96 64 --json out.json   # on a GPU

MJX keeps the ``max_contact_points`` most penetrating contacts per step and its dense solver
pays for every slot, used or not. Each cap runs the same pushes through one jitted ``sim.push``
(second call timed); the outcomes are compared with the first cap's (objects moved more than
0.01 mm, and the largest difference) and with the C engine's. Prints a table and one JSON line.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import tyro
from bench_common import emit, machine_info, machine_line


@dataclasses.dataclass(frozen=True)
class Args:
    caps: tuple[int, ...] = (96, 64, 48)  # the first is the reference the others are compared with
    batch: int = 32
    num_objects: int = 10  # settled drops (without --data)
    data: str | None = None  # a push dataset: its ``batch`` pushes with the most objects, as recorded
    seed: int = 0
    json: str | None = None


def _pushes(args: Args):
    """(world, states [B], pushes [B], primitive config, description)."""
    from mjx_clutter.bench import pushes_at_objects, settled_scenes
    from mjx_clutter.primitives import PrimitiveConfig
    from mjx_clutter.world import POOLS, make_world

    if args.data is None:
        world = make_world(POOLS["vft-10"])
        key = jax.random.key(args.seed)
        states = settled_scenes(world, key, args.batch, args.num_objects, engine="cpu")
        return (world, states, pushes_at_objects(jax.random.fold_in(key, 1), states), PrimitiveConfig(),
                f"{args.batch} settled {args.num_objects}-object drops (vft-10), pushes at objects")
    from mjx_clutter import dataset as ds
    from mjx_clutter.datagen import primitive_config
    from mjx_clutter.world import dataset_world
    from nets.outcome_ceiling import perturbed_pushes, states_from_samples

    d = ds.Dataset(args.data)
    if d.manifest["kind"] != "push":
        raise SystemExit(f"error: {args.data} holds {d.manifest['kind']!r} samples; --data takes push data")
    world = dataset_world(d.manifest)
    active = d.gather(np.arange(min(len(d), 4096)))["active"]
    idx = np.sort(np.argsort(-active.sum(1), kind="stable")[: args.batch])
    raw = d.gather(idx)
    n = active.sum(1)[idx]
    return (world, states_from_samples(world, raw), perturbed_pushes(raw, 0.0, 0.0, np.ones(len(idx))),
            primitive_config(d.manifest["config"]),
            f"the {len(idx)} most crowded pushes of {args.data} ({n.min()}-{n.max()} objects), as recorded")


def main(args: Args) -> dict:
    from mjx_clutter import sim
    from mjx_clutter.bench import time_call
    from mjx_clutter.sim_cpu import CpuBackend
    from mjx_clutter.world import World

    base, states, pushes, pcfg, what = _pushes(args)
    active = np.asarray(states.active)
    cpu = CpuBackend(base, pcfg)
    c_xy = np.asarray(cpu.push(jax.tree.map(np.asarray, states), jax.tree.map(np.asarray, pushes)).poses())[..., :2]
    cpu.close()
    rows, ref = [], None
    for cap in args.caps:
        world = World(base.pool, dataclasses.replace(base.physics, max_contact_points=cap))
        fn = jax.jit(jax.vmap(lambda s, a, w=world: sim.push(w, pcfg, s, a)))
        out, first, dt = time_call(fn, states, pushes, repeats=1)
        xy = np.asarray(out.poses())[..., :2]
        ref = xy if ref is None else ref
        moved = np.linalg.norm(xy - ref, axis=-1)[active] * 1e3
        vs_c = np.linalg.norm(xy - c_xy, axis=-1)[active] * 1e3
        rows.append(dict(cap=cap, s_per_batch=dt, pushes_per_s=len(active) / dt, compile_s=first - dt,
                         ok=float(np.mean(out.ok)), objects=int(moved.size), differing=int((moved > 0.01).sum()),
                         max_diff_mm=float(moved.max()), vs_c_p95_mm=float(np.percentile(vs_c, 95))))
    for r in rows:
        r["speedup"] = rows[0]["s_per_batch"] / r["s_per_batch"]
    info = machine_info(what=what, batch=int(len(active)))
    print(machine_line(info, what))
    print(f"{'cap':>5} {'s/batch':>8} {'pushes/s':>9} {'speed-up':>9} {'differing > 0.01 mm':>20} {'max mm':>7} "
          f"{'vs C p95 mm':>11}")
    for r in rows:
        print(f"{r['cap']:>5} {r['s_per_batch']:>8.2f} {r['pushes_per_s']:>9.1f} {r['speedup']:>8.2f}x "
              f"{r['differing']:>9} of {r['objects']:<7} {r['max_diff_mm']:>7.3f} {r['vs_c_p95_mm']:>11.2f}")
    return dict(info=info, rows=rows)


if __name__ == "__main__":
    a = tyro.cli(Args)
    emit(main(a), a.json)
