"""How far the GN on a window around the target (``nets.gn.grasp_q_window``) is from the whole frame.

Not a test: an accuracy table for choosing ``make_net_fns(gn_window_px=)`` / ``evaluate.py
--gn-window-px``. Scenes are the observations of a grasp dataset (one per scene), each with up to
two visible objects (>= 50 pixels) as the target. For each, the best target-focused grasp
(``target_grasp_q`` in its 64 px window) of the whole-frame map is compared with the window's:

    python benchmarks/gn_window.py --data data/grasp_mixed_test --net-px 160 128 96
    python benchmarks/gn_window.py --data data/grasp_mixed_test --weights nets/weights/gn_gpu --targets 48

``--scored moved`` (the default) is the search's case: the scored observation is the scene with
about a quarter of the other objects moved (up to 3 cm and 20 deg, by ``nets.imagine``) and the
window normalised with statistics from the unmoved scene (``frame_norm_stats``, as the planners
pass their root's; ``--stats cells``, the default: the square's own values in its middle and the
unmoved scene's elsewhere, ``--stats frame``: the unmoved scene's whole frames); ``same``: the
scene itself with its own frame statistics (the window's border error alone); ``own``: the moved
scene with the square's own statistics (no reference).
Columns: the mean dQ (window minus whole frame) and the mean / 90th percentile / max |dQ| of the
best target Q; the share of targets whose
"Q > 0.8" (VFT's grasp rule) agrees; the correlation of the best Q over all targets; the share
whose best grasp is the same (rotation within one step, pixel within 3); the share of target pairs
(best Qs more than 0.05 apart) ordered the same. Prints a table and one JSON line.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro
from bench_common import emit, machine_info, machine_line


@dataclasses.dataclass(frozen=True)
class Args:
    data: str = "data/grasp_mixed_test"  # a grasp dataset folder (python -m mjx_clutter.datagen grasp)
    weights: str = "auto"  # a GN checkpoint folder ("auto": the shipped default GN)
    targets: int = 64  # targets compared (up to two per scene)
    net_px: tuple[int, ...] = (160, 128, 96)  # window squares to compare (multiples of 32)
    align: int = 32  # the squares' grid (32 = the backbone's stride)
    scored: Literal["moved", "same", "own"] = "moved"
    # the reference's statistics: its sums outside each square's middle with the square's own values there
    # ("cells": frame_norm_stats(cells=True), the planners' default), or its whole frames' ("frame")
    stats: Literal["frame", "cells"] = "cells"
    batch: int = 8  # targets per compiled call
    seed: int = 0
    json: str | None = None


def scenes(args: Args):
    """(Obs [n], target slots [n]) from the dataset: distinct scenes, up to two visible targets each."""
    from mjx_clutter.dataset import Dataset
    from nets.training import grasp_obs

    ds = Dataset(args.data)
    f = ds.gather(np.arange(len(ds)), ["colour", "depth", "seg"])
    _, first = np.unique(f["depth"].reshape(len(ds), -1)[:, ::97], axis=0, return_index=True)
    rng = np.random.default_rng(args.seed)
    rows = []
    for i in rng.permutation(first):
        ids, cnt = np.unique(f["seg"][i], return_counts=True)
        visible = [int(s) - 1 for s, c in zip(ids, cnt) if s > 0 and c >= 50]
        rows += [(i, int(t)) for t in rng.permutation(visible)[:2]]
        if len(rows) >= args.targets:
            break
    rows = rows[:args.targets]
    if not rows:
        raise SystemExit(f"gn_window: no scene of {args.data} has an object of 50 pixels or more")
    idx = np.array([r[0] for r in rows])
    return grasp_obs({k: f[k][idx] for k in ("colour", "depth", "seg")}), jnp.asarray([r[1] for r in rows], jnp.int32)


def moved(root, target: jax.Array, seed: int):
    """The scenes with about a quarter of their other slots moved (<= 3 cm, <= 20 deg)."""
    from nets.imagine import imagine

    n, slots = root.seg.shape[0], int(root.seg.max())
    d = jax.random.uniform(jax.random.key(seed + 5), (n, slots, 3), minval=-1, maxval=1) * jnp.array([0.03, 0.03, 0.35])
    pick = jax.random.uniform(jax.random.key(seed + 6), (n, slots)) < 0.25
    pick = pick & (jnp.arange(slots)[None] != target[:, None])
    d = jnp.where(pick[..., None], d, 0.0)
    return jax.jit(jax.vmap(lambda o, dd: imagine(o, o.seg, dd, jnp.ones(slots, bool))))(root, d)


def main(args: Args) -> dict:
    from nets import gn, weights
    from nets.checkpoint import restore_checkpoint

    params, cfg = weights.load_default("gn") if args.weights == "auto" else restore_checkpoint(args.weights)
    root, target = scenes(args)
    obs = root if args.scored == "same" else moved(root, target, args.seed)
    post = functools.partial(gn.target_grasp_q, padded_size=cfg.padded_size, window_px=64)

    def best(q):
        v, k, r, c = gn.best_grasp(q)
        return jnp.stack([v, k.astype(jnp.float32), r.astype(jnp.float32), c.astype(jnp.float32)])

    def full(o, t, ro):
        return best(post(gn.grasp_q_map(params, o, config=cfg, rotation_batch=4), o.seg, t))

    def window(net_px):
        def f(o, t, ro):
            st = None if args.scored == "own" else gn.frame_norm_stats(params, ro, config=cfg, rotation_batch=4,
                                                                         cells=args.stats == "cells")
            q = gn.grasp_q_window(params, o, t, config=cfg, net_px=net_px, align=args.align, frame_stats=st,
                                  rotation_batch=4)
            return best(post(q, o.seg, t))
        return f

    def run(fn):
        fn, out, t0 = jax.jit(jax.vmap(fn)), [], time.perf_counter()
        for s in range(0, len(target), args.batch):
            part = lambda x: x[s:s + args.batch]
            out.append(np.asarray(fn(jax.tree.map(part, obs), target[s:s + args.batch], jax.tree.map(part, root))))
        return np.concatenate(out), time.perf_counter() - t0

    info = machine_info()
    print(machine_line(info, f"{args.weights}, {len(target)} targets of {args.data}, scored {args.scored}, "
                             f"stats {args.stats}, align {args.align}"), flush=True)
    ref, full_s = run(full)
    print(f"whole frames: {full_s:.1f} s (compile included); best target Q mean {ref[:, 0].mean():.3f}\n")
    print(f"{'net_px':>6} {'mean dQ':>8} {'mean |dQ|':>9} {'p90':>6} {'max':>6} {'Q>0.8 agrees':>12} {'corr':>6} "
          f"{'same grasp':>10} {'pairs ordered':>13}")
    rows = []
    i, j = np.triu_indices(len(target), 1)
    apart = np.abs(ref[i, 0] - ref[j, 0]) > 0.05
    for net_px in args.net_px:
        w, secs = run(window(net_px))
        d = np.abs(w[:, 0] - ref[:, 0])
        dk = np.minimum((w[:, 1] - ref[:, 1]) % cfg.num_rotations, (ref[:, 1] - w[:, 1]) % cfg.num_rotations)
        same = (dk <= 1) & (np.hypot(w[:, 2] - ref[:, 2], w[:, 3] - ref[:, 3]) <= 3)
        order = (np.sign(ref[i, 0] - ref[j, 0]) == np.sign(w[i, 0] - w[j, 0]))[apart]
        r = dict(net_px=net_px, mean_dq=float((w[:, 0] - ref[:, 0]).mean()), mean_abs_dq=float(d.mean()),
                 p90_abs_dq=float(np.quantile(d, 0.9)),
                 max_abs_dq=float(d.max()), threshold_agrees=float(((w[:, 0] > 0.8) == (ref[:, 0] > 0.8)).mean()),
                 corr=float(np.corrcoef(w[:, 0], ref[:, 0])[0, 1]), same_grasp=float(same.mean()),
                 pairs_ordered=float(order.mean()) if order.size else float("nan"), seconds=secs)
        rows.append(r)
        print(f"{net_px:6d} {r['mean_dq']:+8.3f} {r['mean_abs_dq']:9.3f} {r['p90_abs_dq']:6.3f} {r['max_abs_dq']:6.3f} "
              f"{r['threshold_agrees']:12.0%} {r['corr']:6.3f} {r['same_grasp']:10.0%} {r['pairs_ordered']:13.1%}",
              flush=True)
    res = dict(info, args=dataclasses.asdict(args), full_s=full_s, rows=rows)
    emit(res, args.json)
    return res


if __name__ == "__main__":
    main(tyro.cli(Args))
