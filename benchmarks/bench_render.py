"""Top-down renders per second (``mjx_clutter.render``): each piece's window of rays vs every ray.

    python benchmarks/bench_render.py                          # vft-10 pool, 10 objects, batch 1 / 64 / 512
    python benchmarks/bench_render.py --pool mixed --num-objects 30 --tilted --batch-sizes 32
    python benchmarks/bench_render.py --json out.json
    python benchmarks/bench_render.py --per-episode --tilted --batch-sizes 10   # lax.map, as the CPU evaluation renders

Scenes are random drops (flat, or ``--tilted``), not settled: the cost of a render depends on the
pool's pieces and the image, not on where the objects lie. Both ways are checked against each
other on the same scenes: the pixels that differ (segment, or depth by more than 0.1 mm) are rays
that graze a piece's edge, which float32 rounding puts on either side. Prints a table and one
JSON line. ``--per-episode`` also times the windowed render one episode after another
(``search.episode_runner.per_episode``: ``lax.map`` on a CPU) and gives, for both ways, the largest
depth difference between a scene rendered in the batch and alone.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import tyro
from bench_common import emit, machine_info, machine_line


@dataclasses.dataclass(frozen=True)
class Args:
    pool: str = "vft-10"
    num_objects: int = 10
    batch_sizes: tuple[int, ...] = (1, 64, 512)
    repeats: int = 3          # timed calls after the compile; the best is reported
    tilted: bool = False      # uniform random orientations instead of flat drops
    per_episode: bool = False  # also the windowed render episode by episode (the CPU evaluation's way)
    seed: int = 0
    json: str | None = None


def batch_vs_alone_m(fn, states, batch_obs) -> float:
    """The largest depth difference (m) between ``batch_obs`` = fn(states) and fn of each scene alone."""
    n = jax.tree.leaves(states)[0].shape[0]
    alone = [fn(jax.tree.map(lambda x, i=i: x[i : i + 1], states)).depth[0] for i in range(n)]
    return max(float(np.abs(np.asarray(batch_obs.depth[i]) - np.asarray(a)).max()) for i, a in enumerate(alone))


def main(args: Args) -> dict:
    from mjx_clutter import render, scenes
    from mjx_clutter.bench import time_call
    from mjx_clutter.state import scene_to_state
    from mjx_clutter.world import make_world
    from search.episode_runner import per_episode

    world = make_world(args.pool)
    make = jax.jit(jax.vmap(lambda k: scene_to_state(world, scenes.random_drop_scene(
        k, world, args.num_objects, random_orientation=args.tilted))))
    states = make(jax.random.split(jax.random.key(args.seed), max(args.batch_sizes)))
    fns = {w: jax.jit(jax.vmap(lambda s, w=w: render.observe(world, s, windowed=w))) for w in (True, False)}
    per_ep = per_episode(lambda s: render.observe(world, s))
    rows = []
    for b in args.batch_sizes:
        sb = jax.tree.map(lambda x: x[:b], states)
        row = dict(batch=b)
        outs = {}
        for w, fn in fns.items():
            outs[w], first, best = time_call(fn, sb, repeats=args.repeats)
            name = "window" if w else "all"
            row[f"{name}_per_s"] = b / best
            row[f"{name}_compile_s"] = first - best
        row["speedup"] = row["window_per_s"] / row["all_per_s"]
        if args.per_episode:
            row["batch_vs_alone_m"] = batch_vs_alone_m(fns[True], sb, outs[True])
            mapped, first, best = time_call(per_ep, sb, repeats=args.repeats)
            row["per_episode_per_s"] = b / best
            row["per_episode_batch_vs_alone_m"] = batch_vs_alone_m(per_ep, sb, mapped)
        # pixels whose ray grazes a piece's edge can fall either way in float32: count them
        differ = (np.asarray(outs[True].seg) != np.asarray(outs[False].seg)) | (
            np.abs(np.asarray(outs[True].depth) - np.asarray(outs[False].depth)) > 1e-4)
        row["pixels_differing"] = int(differ.sum())
        row["pixels"] = int(differ.size)
        rows.append(row)
    info = machine_info(pool=args.pool, slots=world.num_slots, num_objects=args.num_objects, tilted=args.tilted,
                        window_px=render.piece_window_px(world), pieces=int(render.pool_pieces(world)[0].shape[0]))
    print(machine_line(info, f"pool {args.pool} ({info['slots']} slots, {info['pieces']} pieces), "
                             f"{args.num_objects} objects{' tilted' if args.tilted else ''}, 224 x 224 px, "
                             f"window {info['window_px']} px"))
    print(f"{'batch':>6} {'window img/s':>13} {'all img/s':>11} {'speed-up':>9} {'pixels differing':>17}")
    for r in rows:
        print(f"{r['batch']:>6} {r['window_per_s']:>13.1f} {r['all_per_s']:>11.1f} {r['speedup']:>8.1f}x "
              f"{r['pixels_differing']:>7} of {r['pixels']:<9}")
    if args.per_episode:
        print(f"\n{'batch':>6} {'vmap img/s':>11} {'per-episode img/s':>18} {'batch vs alone, vmap':>21} "
              f"{'per-episode':>12}")
        for r in rows:
            print(f"{r['batch']:>6} {r['window_per_s']:>11.1f} {r['per_episode_per_s']:>18.1f} "
                  f"{r['batch_vs_alone_m']:>19.1e} m {r['per_episode_batch_vs_alone_m']:>10.1e} m")
    return dict(info=info, rows=rows)


if __name__ == "__main__":
    a = tyro.cli(Args)
    emit(main(a), a.json)
