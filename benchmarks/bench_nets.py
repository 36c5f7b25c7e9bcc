"""Throughput of the networks: DIPN push predictions, GN heightmaps (all 16 rotations), imagination.

Not a test. Prints a table and one JSON line (``--json PATH`` also writes it to a file).

    python benchmarks/bench_nets.py                       # defaults: K = 1,16,64,256; GN batch 1,4,16
    python benchmarks/bench_nets.py --dtype bfloat16 --gn-config paper --gn-batch 1,8,32
    python benchmarks/bench_nets.py --k 256,1024 --scenes 4 --skip-gn
    python benchmarks/bench_nets.py --gn-config tiny --dipn-config small --k 4 --gn-batch 1 --repeats 2  # CPU smoke

Rows:
* dipn: ``scenes`` observations x ``K`` candidate pushes in one jitted call
  (``vmap(vmap(predict_world_deltas))``), scenes of ``--objects`` objects in ``--slots`` slots.
  ``pushes/s`` = scenes * K / time; ``obj_pred/s`` multiplies by the object count.
* imagine: the same scenes x K synthetic observations (``vmap(imagine)``), images/s.
* gn: a batch of B heightmaps, all 16 rotations each (``vmap(grasp_q_map)``), heightmaps/s;
  gn+target: the map plus the target-focused post-processing; gn+fingers: the map with the
  finger check (``finger_clear_map``) applied, as ``evaluate.py`` scores clutter removal;
  gn[conv]: the map with the gripper convs computed directly (``--gripper-impl matmul conv``).
  ``TFLOP/s`` = XLA's FLOP count of the lowered call / time (for gn rows: of the net with direct
  convs, so every implementation is credited with the same model FLOPs); ``of peak`` divides it by the
  card's dense bf16 matrix rate (``--peak-tflops``, or a table of known cards; H100 / H200 SXM:
  989 TFLOP/s), whatever ``--dtype`` is.
Times are medians over ``--repeats`` calls after ``--warmup`` calls (compile time reported apart).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from mjx_clutter import geometry
from mjx_clutter.types import Obs, PushAction
from nets import dipn, gn
from nets.imagine import imagine
from nets.layers import count_params
from nets.testing import draw, random_shapes
from nets.train_presets import PRESETS
from search.models import NetParams, make_net_fns

GN_CONFIGS = {"default": gn.GNConfig, "paper": gn.GNConfig.paper, "tiny": gn.GNConfig.tiny,
              "cpu": lambda: PRESETS["gn-cpu"].gn}  # cpu: the shipped CPU GN's size (train.py --preset gn-cpu)
DIPN_CONFIGS = {"default": dipn.DIPNConfig, "icra": dipn.DIPNConfig.icra, "small": dipn.DIPNConfig.small}


# Dense bf16 tensor-core rate (TFLOP/s, no sparsity) by a substring of jax's device_kind.
BF16_PEAK_TFLOPS = {"H100": 989.4, "H200": 989.4, "A100": 312.0, "L4": 121.0}


def _bf16_peak(device_kind: str) -> float | None:
    return next((v for k, v in BF16_PEAK_TFLOPS.items() if k in device_kind), None)


def _flops(fn, args) -> float | None:
    """XLA's FLOP count of one call (multiply-add = 2), or None if it gives none. Counted on the
    lowered, unoptimised program: after compilation for a GPU, convolutions become cuDNN custom
    calls that XLA's cost model does not count (one H100 reported 0.5 of 98 GFLOP per GN map)."""
    try:
        cost = fn.lower(*args).cost_analysis()
    except Exception:  # noqa: BLE001 - a missing cost model only drops the column
        return None
    cost = cost[0] if isinstance(cost, (list, tuple)) and cost else cost
    flops = (cost or {}).get("flops")
    return float(flops) if flops and flops > 0 else None


def _ints(s: str) -> list[int]:
    return [int(x) for x in s.split(",") if x]


def _time(fn, args, warmup: int, repeats: int) -> tuple[float, float]:
    """(compile + first call seconds, median seconds per call)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    for _ in range(max(warmup - 1, 0)):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return first, float(np.median(times))


def _scenes(rng, num_scenes: int, num_objects: int, size: int) -> Obs:
    obs = [draw(random_shapes(rng, num_objects, size), size) for _ in range(num_scenes)]
    return jax.tree.map(lambda *xs: jnp.asarray(np.stack(xs)), *obs)


def _pushes(rng, num_scenes: int, k: int, size: int) -> PushAction:
    start_px = rng.uniform(20, size - 20, (num_scenes, k, 2)).astype(np.float32)
    return PushAction.make(geometry.pixel_to_world(jnp.asarray(start_px)),
                           jnp.asarray(rng.uniform(-np.pi, np.pi, (num_scenes, k)), jnp.float32), 0.074)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--gn-config", choices=sorted(GN_CONFIGS), default="default")
    ap.add_argument("--dipn-config", choices=sorted(DIPN_CONFIGS), default="default")
    ap.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32")
    ap.add_argument("--k", type=_ints, default=[1, 16, 64, 256], help="DIPN candidate pushes per scene")
    ap.add_argument("--scenes", type=int, default=1, help="scenes per DIPN / imagine call")
    ap.add_argument("--objects", type=int, default=10, help="objects per scene")
    ap.add_argument("--slots", type=int, default=16, help="object slots O (>= objects)")
    ap.add_argument("--gn-batch", type=_ints, default=[1, 4, 16], help="GN heightmaps per call")
    ap.add_argument("--gripper-impl", nargs="+", choices=["matmul", "conv"], default=["matmul"],
                    help="GN gripper-conv implementations to time (a 'gn[conv]' row per extra one)")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-gn", action="store_true")
    ap.add_argument("--skip-dipn", action="store_true")
    ap.add_argument("--skip-imagine", action="store_true")
    ap.add_argument("--peak-tflops", type=float, default=None,
                    help="the card's dense bf16 matrix rate for the 'of peak' column (default: known cards)")
    ap.add_argument("--json", default=None, help="also write the results JSON here")
    args = ap.parse_args(argv)
    if args.slots < args.objects:
        ap.error("--slots must be >= --objects")

    rng = np.random.default_rng(args.seed)
    gcfg = dataclasses.replace(GN_CONFIGS[args.gn_config](), dtype=args.dtype)
    dcfg = dataclasses.replace(DIPN_CONFIGS[args.dipn_config](), dtype=args.dtype)
    dev = jax.devices()[0]
    peak = args.peak_tflops or _bf16_peak(getattr(dev, "device_kind", ""))
    result = {"bf16_peak_tflops": peak, "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
              "jax": jax.__version__,
              "dtype": args.dtype, "gn_config": args.gn_config, "dipn_config": args.dipn_config,
              "objects": args.objects, "slots": args.slots, "rows": []}
    rows = result["rows"]
    active = jnp.arange(args.slots) < args.objects

    if not args.skip_dipn or not args.skip_imagine:
        dparams = dipn.init_dipn(jax.random.key(args.seed), dcfg)
        result["dipn_params"] = count_params(dparams)
        size = dcfg.image_size
        obs = _scenes(rng, args.scenes, args.objects, size)
        predict = jax.jit(jax.vmap(jax.vmap(
            lambda p, o, a, pu: dipn.predict_world_deltas(p, o, a, pu, config=dcfg),
            in_axes=(None, None, None, 0)), in_axes=(None, 0, None, 0)))
        imag = jax.jit(jax.vmap(jax.vmap(imagine, in_axes=(None, None, 0, None)), in_axes=(0, 0, 0, None)))
        for k in args.k:
            pushes = _pushes(rng, args.scenes, k, size)
            n = args.scenes * k
            if not args.skip_dipn:
                first, dt = _time(predict, (dparams, obs, active, pushes), args.warmup, args.repeats)
                rows.append({"net": "dipn", "scenes": args.scenes, "K": k, "calls_per_s": 1 / dt,
                             "pushes_per_s": n / dt, "obj_pred_per_s": n * args.objects / dt,
                             "ms_per_call": 1e3 * dt, "first_call_s": first})
            if not args.skip_imagine:
                deltas = jnp.asarray(rng.normal(0, 0.01, (args.scenes, k, args.slots, 3)), jnp.float32)
                first, dt = _time(imag, (obs, obs.seg, deltas, active), args.warmup, args.repeats)
                rows.append({"net": "imagine", "scenes": args.scenes, "K": k, "calls_per_s": 1 / dt,
                             "images_per_s": n / dt, "ms_per_call": 1e3 * dt, "first_call_s": first})

    if not args.skip_gn:
        gparams = gn.init_gn(jax.random.key(args.seed + 1), gcfg)
        result["gn_params"] = count_params(gparams)
        qmaps = {impl: jax.jit(jax.vmap(functools.partial(gn.grasp_q_map, config=dataclasses.replace(
            gcfg, gripper_impl=impl)), in_axes=(None, 0))) for impl in dict.fromkeys(args.gripper_impl + ["conv"])}
        gcfg = dataclasses.replace(gcfg, gripper_impl=args.gripper_impl[0])
        qmap = qmaps[gcfg.gripper_impl]

        def with_target(p, o):
            q = gn.grasp_q_map(p, o, config=gcfg)
            t = gn.target_grasp_q(q, o.seg, 0, padded_size=gcfg.padded_size, window_px=64)  # as the planners
            return gn.best_grasp(t)[0]

        checked = make_net_fns(gcfg, finger_check=gn.FingerCheck()).grasp_q_fn  # what the planners read

        def with_fingers(p, o):
            return checked(NetParams(gn=p, dipn=None), o)

        qtarget = jax.jit(jax.vmap(with_target, in_axes=(None, 0)))
        qfingers = jax.jit(jax.vmap(with_fingers, in_axes=(None, 0)))
        for b in args.gn_batch:
            obs = _scenes(rng, b, args.objects, gcfg.image_size)
            model_flops = _flops(qmaps["conv"], (gparams, obs))  # the net's own FLOPs (direct convs)
            maps = [("gn", qmap)] + [(f"gn[{impl}]", qmaps[impl]) for impl in args.gripper_impl[1:]]
            rows_fns = [(name, fn, model_flops) for name, fn in maps]
            rows_fns += [(name, fn, _flops(fn, (gparams, obs))) for name, fn in (("gn+target", qtarget),
                                                                                 ("gn+fingers", qfingers))]
            for name, fn, flops in rows_fns:
                first, dt = _time(fn, (gparams, obs), args.warmup, args.repeats)
                tflops = flops / dt / 1e12 if flops else None
                rows.append({"net": name, "batch": b, "calls_per_s": 1 / dt, "heightmaps_per_s": b / dt,
                             "rotations_per_s": b * gcfg.num_rotations / dt, "ms_per_call": 1e3 * dt,
                             "first_call_s": first, "gflop_per_call": flops / 1e9 if flops else None,
                             "tflops": tflops, "of_bf16_peak": tflops / peak if tflops and peak else None})

    print(f"device {result['device']}  jax {result['jax']}  dtype {args.dtype}  "
          f"GN {args.gn_config} ({result.get('gn_params', '-')} params)  "
          f"DIPN {args.dipn_config} ({result.get('dipn_params', '-')} params)  "
          f"{args.objects} objects / {args.slots} slots")
    print(f"{'net':<10} {'size':>12} {'ms/call':>10} {'items/s':>12} {'unit':<12} {'first call s':>12} "
          f"{'TFLOP/s':>8} {'of peak':>8}")
    for r in rows:
        if r["net"] in ("dipn", "imagine"):
            size, rate = f"{r['scenes']}x K={r['K']}", r.get("pushes_per_s", r.get("images_per_s"))
            unit = "pushes/s" if r["net"] == "dipn" else "images/s"
        else:
            size, rate, unit = f"B={r['batch']}", r["heightmaps_per_s"], "heightmaps/s"
        tf, frac = r.get("tflops"), r.get("of_bf16_peak")
        print(f"{r['net']:<10} {size:>12} {r['ms_per_call']:>10.2f} {rate:>12.1f} {unit:<12} "
              f"{r['first_call_s']:>12.1f} {f'{tf:.3g}' if tf else '-':>8} {f'{100 * frac:.1f}%' if frac else '-':>8}")
    text = json.dumps(result)
    print("JSON " + text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
