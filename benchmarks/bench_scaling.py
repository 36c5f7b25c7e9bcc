"""Multi-device scaling of push data generation and DIPN / GN training, in one run.

    python benchmarks/bench_scaling.py                          # 1, 2, 4, 8 devices (those present)
    python benchmarks/bench_scaling.py --devices 1 2 --train-nets dipn --json out.json
    XLA_FLAGS=--xla_force_host_platform_device_count=2 python benchmarks/bench_scaling.py --devices 1 2 \
        --gen-batch-per-device 8 --gen-pool tiny --train-preset-dipn dipn-debug --skip-gn   # CPU smoke run

Weak scaling: the per-device batch is fixed, so the batch on n devices is n times larger.
Efficiency = rate(n) / (n * rate(1)), each rate the median of timed repeats after a compile.
Data generation times the compiled generator (scene, settle, candidates, push; no disk writes);
training times the compiled chunk of ``nets.training`` on synthetic batches. Not a test: prints a
table and one JSON line.
"""

from __future__ import annotations

import dataclasses
import json
import time

import jax
import numpy as np
import tyro
from bench_common import emit, machine_info, synthetic_chunk


@dataclasses.dataclass(frozen=True)
class Args:
    devices: tuple[int, ...] = (1, 2, 4, 8)
    gen_batch_per_device: int = 2048
    gen_pool: str = "vft-10"
    gen_repeats: int = 3
    skip_gen: bool = False
    train_preset_dipn: str = "dipn-paper"
    train_preset_gn: str = "gn-paper"
    train_batch_per_device: int = 0  # 0 = the preset's batch size
    chunk_steps: int = 5
    train_repeats: int = 3
    skip_dipn: bool = False
    skip_gn: bool = False
    json: str | None = None


def _median_time(fn, repeats: int) -> tuple[float, float]:
    """(first call s (compile included), median of ``repeats`` later calls s)."""
    t0 = time.perf_counter()
    fn(0)
    first = time.perf_counter() - t0
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        fn(i + 1)
        times.append(time.perf_counter() - t0)
    return first, float(np.median(times))


def bench_gen(args: Args, n: int) -> dict:
    from mjx_clutter.datagen import PushGenConfig, _Generator

    batch = args.gen_batch_per_device * n
    gen = _Generator("push", PushGenConfig(batch=batch, pool=args.gen_pool, devices=n, progress=False))
    kept = []

    def call(i):
        _, reason = gen(i)
        kept.append(float(np.mean(reason == 0)))

    first, dt = _median_time(call, args.gen_repeats)
    return dict(job="datagen push", devices=n, batch=batch, per_s=batch / dt, compile_s=first - dt,
                kept=float(np.mean(kept)))


def bench_train(args: Args, net: str, n: int) -> dict:
    from mjx_clutter.world import POOLS
    from nets import training
    from nets.parallel import ParallelConfig, make_data_parallel
    from nets.train_presets import PRESETS

    cfg = PRESETS[args.train_preset_dipn if net == "dipn" else args.train_preset_gn]
    batch = (args.train_batch_per_device or cfg.train.batch_size) * n
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, batch_size=batch, chunk_steps=args.chunk_steps),
                              parallel=ParallelConfig(devices=n))
    dp = make_data_parallel(cfg.parallel, batch)
    pool = [list(x) for x in POOLS["vft-10" if net == "dipn" else "tiny"].slots]
    slots = sum(c for _, c in pool)
    world = training.world_from_pool(pool) if net == "dipn" else None
    variants = training.sweep_variants(cfg)
    box = dict(state=dp.replicate(training.init_stacked_state(cfg, variants)))
    hp = dp.replicate(training.stacked_hparams(variants))
    fn = training.make_train_chunk(cfg, world, dp)
    t = args.chunk_steps
    data = dp.shard(synthetic_chunk(net, t, batch, slots), 1)

    def call(i):
        box["state"], out = fn(box["state"], hp, data)
        jax.block_until_ready(out)

    first, dt = _median_time(call, args.train_repeats)
    return dict(job=f"train {net}", devices=n, batch=batch, per_s=t * batch / dt, compile_s=first - dt,
                step_ms=1000 * dt / t)


def main(args: Args) -> list[dict]:
    have = len(jax.local_devices())
    counts = [n for n in args.devices if n <= have]
    if not counts:
        raise SystemExit(f"none of --devices {args.devices} fit the {have} local device(s)")
    rows = []
    jobs = ([] if args.skip_gen else [("gen", None)]) + [("train", net) for net, skip in
                                                         (("dipn", args.skip_dipn), ("gn", args.skip_gn)) if not skip]
    for kind, net in jobs:
        base = None
        for n in counts:
            r = bench_gen(args, n) if kind == "gen" else bench_train(args, net, n)
            base = base or (r["per_s"] if n == 1 else None)
            r["efficiency"] = r["per_s"] / (n * base) if base else None
            rows.append(r)
            print("# row " + json.dumps(r), flush=True)
    machine = machine_info(local_devices=have)
    print(f"# {machine['device']} x{have} ({machine['platform']}), jax {machine['jax']}")
    print(f"{'job':>13} {'devices':>7} {'batch':>7} {'per s':>10} {'efficiency':>10} {'compile s':>9}")
    for r in rows:
        eff = f"{r['efficiency']:.2f}" if r["efficiency"] is not None else "-"
        print(f"{r['job']:>13} {r['devices']:>7} {r['batch']:>7} {r['per_s']:>10.1f} {eff:>10} {r['compile_s']:>9.1f}")
    emit(dict(machine=machine, rows=rows), args.json)
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
