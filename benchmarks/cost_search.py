"""What one VFT decision costs, by XLA's own counts: FLOPs and bytes of each network call.

Not a test, and no timing: each piece (GN map over all rotations, DIPN on K pushes, imagination
of K scenes) is lowered and compiled for this machine's backend and its ``cost_analysis()`` read.
The per-decision total follows the search's call counts at a budget (``search.vft.run_search``,
rollout "random", score_children "visited" with roll-out picks of m): per iteration one
expansion of K children, max_depth - 2 roll-out picks of m, and max_depth GN maps.

    python benchmarks/cost_search.py                          # shipped nets, VFT's budget
    python benchmarks/cost_search.py --iterations 150 --num-candidates 64 --rollout-candidates 8 \\
        --target-decisions-per-s 20 --json cost.json

Counts are those of the backend it runs on (XLA:CPU on a laptop); a GPU's fusion moves bytes
differently, so read "bytes" as a guide, FLOPs as close.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import tyro
from bench_common import emit, machine_info, machine_line, shipped_nets

from mjx_clutter import geometry
from mjx_clutter.types import Obs, PushAction


@dataclasses.dataclass(frozen=True)
class CostArgs:
    iterations: int = 150  # VFT's budget
    max_depth: int = 4
    num_candidates: int = 64  # K children per expansion
    rollout_candidates: int = 8  # m pushes a roll-out pick predicts
    num_slots: int = 16
    num_objects: int = 8
    dtype: str = "float32"  # the nets' compute dtype
    gripper_impl: str = ""  # GN gripper convs: "" = as shipped, "matmul" or "conv" (nets.gn.GNConfig)
    target_decisions_per_s: float = 20.0  # the rate the table converts into TFLOP/s and TB/s
    json: str | None = None


def cost(fn, *args) -> tuple[float, float]:
    """(FLOPs, bytes accessed) of jit(fn)(*args) by XLA's cost analysis on this backend."""
    ca = jax.jit(fn).lower(*args).compile().cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    return float(ca.get("flops", float("nan"))), float(ca.get("bytes accessed", float("nan")))


def main(args: CostArgs) -> dict:
    from search.models import make_net_fns

    if args.max_depth < 2:
        raise SystemExit(f"--max-depth must be >= 2 for roll-out picks, got {args.max_depth}")
    params, gn_cfg, dipn_cfg = shipped_nets("cost_search")
    gn_cfg, dipn_cfg = (dataclasses.replace(c, dtype=args.dtype) for c in (gn_cfg, dipn_cfg))
    if args.gripper_impl:
        gn_cfg = dataclasses.replace(gn_cfg, gripper_impl=args.gripper_impl)
    nets = make_net_fns(gn_cfg, dipn_cfg)
    h, o = geometry.IMAGE_SIZE, args.num_slots
    obs = Obs(jnp.zeros((h, h, 3), jnp.uint8), jnp.zeros((h, h), jnp.float32), jnp.zeros((h, h), jnp.int32))
    active = jnp.arange(o) < args.num_objects

    def dipn_and_imagine(k: int) -> tuple[tuple[float, float], tuple[float, float]]:
        pushes = PushAction.make(jnp.zeros((k, 2)), jnp.zeros(k), jnp.full(k, 0.074))
        d = cost(nets.push_predict_fn, params, obs, active, pushes)
        deltas = jnp.zeros((k, o, 3))
        i = cost(lambda ob, dd, a: jax.vmap(lambda x: nets.imagine_fn(ob, x, a))(dd), obs, deltas, active)
        return d, i

    k, m, depth = args.num_candidates, args.rollout_candidates, args.max_depth
    gn = cost(nets.grasp_q_fn, params, obs)
    dipn_k, imag_k = dipn_and_imagine(k)
    dipn_m, imag_m = dipn_and_imagine(m)
    picks, maps = depth - 2, depth  # roll-out steps after the first; GN maps (new node + each step)
    pieces = [
        (f"GN map, {gn_cfg.num_rotations} x {gn_cfg.padded_size} px, {gn_cfg.gripper_impl}", gn, maps),
        (f"DIPN, K = {k}", dipn_k, 1),
        (f"imagination, K = {k}", imag_k, 1),
        (f"DIPN, m = {m}", dipn_m, picks),
        (f"imagination, m = {m}", imag_m, picks),
    ]
    rows = []
    for name, (f, b), n in pieces:
        rows.append(dict(piece=name, gflop=f / 1e9, mb=b / 1e6, calls_per_iteration=n,
                         gflop_per_decision=f * n * args.iterations / 1e9))
    tot_f = sum(r["gflop_per_decision"] for r in rows) * 1e9
    tot_b = sum(r["mb"] * 1e6 * r["calls_per_iteration"] * args.iterations for r in rows)
    for r in rows:
        r["share"] = r["gflop_per_decision"] * 1e9 / tot_f
    res = dict(machine_info(), args=dataclasses.asdict(args), rows=rows,
               tflop_per_decision=tot_f / 1e12, tb_per_decision=tot_b / 1e12,
               tflop_s_needed=tot_f * args.target_decisions_per_s / 1e12,
               tb_s_needed=tot_b * args.target_decisions_per_s / 1e12)
    print(machine_line(res, f"shipped nets, {args.dtype}; {args.iterations} iterations, K = {k}, m = {m}, "
                            f"depth {depth}; one episode's decision"))
    print(f"{'piece':44} {'GFLOP':>8} {'MB':>8} {'per iter':>8} {'GFLOP/decision':>15} {'share':>6}")
    for r in rows:
        print(f"{r['piece']:44} {r['gflop']:8.3f} {r['mb']:8.0f} {r['calls_per_iteration']:8d} "
              f"{r['gflop_per_decision']:15.0f} {r['share']:6.1%}")
    print(f"# per decision: {res['tflop_per_decision']:.2f} TFLOP, {res['tb_per_decision']:.2f} TB accessed; "
          f"{args.target_decisions_per_s:g} decisions/s need {res['tflop_s_needed']:.0f} TFLOP/s and "
          f"{res['tb_s_needed']:.1f} TB/s")
    emit(res, args.json)
    return res


if __name__ == "__main__":
    main(tyro.cli(CostArgs))
