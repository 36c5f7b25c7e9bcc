"""Training throughput (samples/s) of GN and DIPN: the compiled chunk of ``nets.training``.

    python benchmarks/bench_train.py                       # both nets, debug presets
    python benchmarks/bench_train.py --nets dipn --preset-dipn dipn-cpu --batch-size 32
    python benchmarks/bench_train.py --dtype bfloat16 --variants 2 --json out.json
    python benchmarks/bench_train.py --step-loops scan python   # a chunk as one lax.scan vs per-step calls

Synthetic batches in the datagen format (the real render + loss + optimiser step runs, the data
loader does not). Compile time is reported separately. Prints a table and one JSON line.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Literal

import jax
import numpy as np
import tyro
from bench_common import emit, machine_info, synthetic_chunk


@dataclasses.dataclass(frozen=True)
class Args:
    nets: tuple[Literal["dipn", "gn"], ...] = ("dipn", "gn")
    preset_dipn: str = "dipn-debug"
    preset_gn: str = "gn-debug"
    batch_size: int = 0      # 0 = the preset's
    chunk_steps: int = 5
    chunks: int = 3          # timed chunks after the compile
    variants: int = 1        # R sweep variants (seeds) trained at once
    dtype: Literal["float32", "bfloat16"] = "float32"
    pool: str = "tiny"       # slot pool of the synthetic push scenes
    step_loops: tuple[Literal["auto", "scan", "python"], ...] = ("auto",)  # --train.step-loop values, one row each
    json: str | None = None


def bench(net: str, args: Args, step_loop: str) -> dict:
    from mjx_clutter.world import POOLS
    from nets import training
    from nets.train_presets import PRESETS

    cfg = PRESETS[args.preset_dipn if net == "dipn" else args.preset_gn]
    tr = dataclasses.replace(cfg.train, chunk_steps=args.chunk_steps,
                             batch_size=args.batch_size or cfg.train.batch_size, step_loop=step_loop)
    cfg = dataclasses.replace(cfg, train=tr, dipn=dataclasses.replace(cfg.dipn, dtype=args.dtype),
                              gn=dataclasses.replace(cfg.gn, dtype=args.dtype),
                              sweep=training.SweepConfig(seeds=tuple(range(args.variants))))
    pool = [list(x) for x in POOLS[args.pool].slots]
    world = training.world_from_pool(pool) if net == "dipn" else None
    variants = training.sweep_variants(cfg)
    state = training.init_stacked_state(cfg, variants)
    hp = training.stacked_hparams(variants)
    fn = training.make_train_chunk(cfg, world)
    data = synthetic_chunk(net, tr.chunk_steps, tr.batch_size, sum(c for _, c in pool))
    tic = time.perf_counter()
    state, out = fn(state, hp, data)
    jax.block_until_ready(out)
    compile_s = time.perf_counter() - tic
    times = []
    for _ in range(args.chunks):
        tic = time.perf_counter()
        state, out = fn(state, hp, data)
        jax.block_until_ready(out)
        times.append(time.perf_counter() - tic)
    per_chunk = float(np.median(times))
    samples = tr.chunk_steps * tr.batch_size * args.variants
    params = sum(x.size for x in jax.tree.leaves(training.unstack(state.params, 0)))
    return dict(net=net, preset=cfg.name, params=int(params), batch_size=tr.batch_size, variants=args.variants,
                step_loop=training.resolve_step_loop(tr),
                dtype=args.dtype, pool=args.pool, compile_s=round(compile_s, 2),
                step_ms=round(1000 * per_chunk / tr.chunk_steps, 1),
                samples_per_s=round(samples / per_chunk, 2), final_loss=float(np.mean(out["loss"][-1])))


def main(args: Args) -> list[dict]:
    rows = [bench(n, args, loop) for n in args.nets for loop in args.step_loops]
    machine = machine_info()
    print(f"{'net':5} {'preset':11} {'params':>9} {'batch':>5} {'R':>2} {'dtype':9} {'compile s':>9} "
          f"{'loop':>6} {'step ms':>8} {'samples/s':>9}")
    for r in rows:
        print(f"{r['net']:5} {r['preset']:11} {r['params']:9d} {r['batch_size']:5d} {r['variants']:2d} "
              f"{r['dtype']:9} {r['compile_s']:9.1f} {r['step_loop']:>6} {r['step_ms']:8.1f} {r['samples_per_s']:9.1f}")
    emit(dict(machine=machine, results=rows), args.json)
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
