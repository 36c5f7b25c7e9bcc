"""Search benchmark: time per VFT decision, decisions/s, node evaluations/s, memory per node.

    python benchmarks/bench_search.py                           # stub networks, defaults below
    python benchmarks/bench_search.py --batch-sizes 1 256 1024 --width 1024 --layers 4
    python benchmarks/bench_search.py --real-nets --real-batch-sizes 1 8   # nets/ GN + DIPN (random init)
    python benchmarks/bench_search.py --json bench_search.json
    python benchmarks/bench_search.py --real-nets --real-iterations 150 --score-children all visited

Stub networks (``search.testing.make_cost_model``): pose-delta states, K random candidates, one
MLP call on [K, ...] per expansion whose width/layers set the cost (FLOPs printed), so the search's
own overhead can be read off against network cost. "expand calls" counts the model calls the
compiled program executes per decision (1 root + per iteration 1 (rollout none) or max_depth - 1
(random roll-outs); under vmap every call runs), "child evals/s" = expand calls x K x B / time.
Compile time is reported apart from run time. Memory per node = tree bytes / (B x N); for real
nets, "temp_mib_per_episode" = XLA's scratch memory of the compiled decision / B (what bounds B).
``--score-children``: "all" scores every child of an expansion (one reward call on K), "visited"
scores a child only when the search reads its reward (same decisions; rollout "random" only),
so "reward_states" counts K per expansion for "all" and one state per read for "visited";
``--rollout-candidates m`` (with "visited") labels its rows "visited m=<m>".
A batch of 1 runs the search unbatched (no vmap: its lax.conds skip the work they guard).
"""

from __future__ import annotations

import dataclasses
import functools
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import tyro
from bench_common import emit, planned_scene, shipped_nets

from mjx_clutter.bench import PrintedRows
from search.testing import cost_root, init_cost_params, make_cost_model
from search.tree import SearchConfig, SearchHParams, bytes_per_node
from search.vft import search_batch


@dataclasses.dataclass(frozen=True)
class BenchArgs:
    iterations: int = 150
    max_depth: int = 4
    num_candidates: int = 64
    num_slots: int = 16
    rollout: str = "random"  # "random" | "none"
    batch_sizes: tuple[int, ...] = (1, 256)
    width: int = 256  # stub network width
    layers: int = 2  # stub network hidden layers
    repeats: int = 3
    real_nets: bool = False
    compact_slots: bool = True  # real nets: plan on the scene's 8 occupied slots only, as evaluate.py does
    real_batch_sizes: tuple[int, ...] = (1,)
    real_iterations: int | None = None  # default: iterations
    real_repeats: int = 1  # timed decisions after the first; 0 = time the first (compiled ahead of time)
    dtype: str = "float32"  # real nets' compute dtype: "float32" | "bfloat16" (parameters stay float32)
    score_children: tuple[str, ...] = ("all", "visited")  # "visited" needs rollout "random"
    rollout_candidates: tuple[int, ...] = (0,)  # with "visited": m > 0 = roll-out picks predict m at a time
    batch_scores: tuple[bool, ...] = (False,)  # with "visited": SearchConfig.batch_scores values, a row each
    candidate_batch: int = 0  # real nets: children per chunk of an expansion (0 = all K at once)
    gn_rotation_batch: int = 0  # real nets: GN rotations per pass (0 = all 16 at once)
    gn_preset: str = "default"  # "default" | "paper" | "tiny224" | "shipped" (both nets from nets/weights)
    json: str | None = None


def _time(fn, *args, repeats: int):
    """(first call s, median of ``repeats`` later calls s (the first call's time if 0), output)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    if repeats == 0:
        return first, first, out
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - t0)
    return first, statistics.median(runs), out


def _temp_bytes(compiled) -> int | None:
    """XLA's scratch memory of a compiled call (bytes), or None where the backend gives none."""
    try:
        return int(compiled.memory_analysis().temp_size_in_bytes)
    except Exception:  # noqa: BLE001 - a missing memory analysis only drops the column
        return None


def _expand_calls(cfg: SearchConfig) -> int:
    per_iter = max(cfg.max_depth - 1, 1) if cfg.rollout == "random" else 1
    return 1 + cfg.num_iterations * per_iter


def _score_modes(args: BenchArgs) -> tuple[tuple[str, int, bool], ...]:
    """(score_children, rollout_candidates, batch_scores) to time."""
    modes = tuple(m for m in args.score_children if args.rollout == "random" or m == "all") or ("all",)
    return tuple((s, r, bs) for s in modes for r in (args.rollout_candidates if s == "visited" else (0,))
                 for bs in (args.batch_scores if s == "visited" else (False,)))


def _mode_label(score_children: str, m: int, batched: bool = False) -> str:
    return (score_children if m == 0 else f"{score_children} m={m}") + (" batched" if batched else "")


def _reward_states(cfg: SearchConfig, k: int) -> int:
    """States the reward function scores per decision (upper bound): K per expansion ("all"),
    or the new node plus one pick per roll-out step ("visited")."""
    if cfg.score_children == "visited":
        return cfg.num_iterations * (1 + max(cfg.max_depth - 1, 1))
    return _expand_calls(cfg) * k


def bench_stub(args: BenchArgs) -> list[dict]:
    model = make_cost_model(args.num_candidates, args.num_slots)
    params = init_cost_params(jax.random.key(0), args.num_slots, args.width, args.layers)
    flops_per_expand = 2 * args.num_candidates * sum(w.shape[0] * w.shape[1] for w, _ in params)
    hp = SearchHParams.vft()
    root1 = cost_root(args.num_slots)
    rows = PrintedRows()
    for b, (mode, m, bs) in [(b, m) for b in args.batch_sizes for m in _score_modes(args)]:
        cfg = SearchConfig(num_iterations=args.iterations, max_depth=args.max_depth, rollout=args.rollout,
                           score_children=mode, rollout_candidates=m, batch_scores=bs)
        roots = cost_root(args.num_slots, b)
        keys = jax.random.split(jax.random.key(1), b)
        fn = jax.jit(functools.partial(search_batch, model, cfg))
        out_shape = jax.eval_shape(fn, params, keys, roots, hp)
        mem = bytes_per_node(out_shape.tree)
        first, t, _ = _time(fn, params, keys, roots, hp, repeats=args.repeats)

        # one expansion alone (same batch) to separate network cost from search overhead
        exp_fn = jax.jit(jax.vmap(lambda k, s: model.expand(params, k, s, root1.prev_push, True)))
        _, t_exp, _ = _time(exp_fn, keys, roots.state, repeats=args.repeats)
        calls = _expand_calls(cfg)
        rows.append(dict(
            nets="stub", batch=b, iterations=cfg.num_iterations, K=args.num_candidates, O=args.num_slots,
            rollout=cfg.rollout, score_children=_mode_label(mode, m, bs),
            reward_states=_reward_states(cfg, args.num_candidates),
            compile_s=first - t, time_per_decision_s=t, decisions_per_s=b / t,
            expand_calls=calls, child_evals_per_s=calls * args.num_candidates * b / t,
            tree_nodes=cfg.num_nodes, bytes_per_node=mem, tree_mb=mem * cfg.num_nodes * b / 2**20,
            expand_time_s=t_exp, network_share=min(calls * t_exp / t, 1.0),
            stub_mflop_per_expand=flops_per_expand / 1e6, temp_mib_per_episode=float("nan"),
        ))
    return list(rows)


def bench_real(args: BenchArgs) -> list[dict]:
    try:
        from nets.dipn import DIPNConfig
        from nets.gn import GNConfig
        from search.models import init_net_params, make_net_fns
    except ImportError as e:  # nets/ not importable here
        print(f"real nets skipped: {e}")
        return []
    from search.planners import PlannerHParams, make_vft_planner

    o = args.num_slots
    if args.gn_preset == "shipped":  # the weights in nets/weights (what evaluate.py runs)
        params, gn_cfg, dipn_cfg = shipped_nets("--gn-preset shipped")
    else:
        gn_cfg = {"default": GNConfig(), "paper": GNConfig.paper(),
                  "tiny224": GNConfig.tiny(image_size=224, padded_size=320)}[args.gn_preset]
        dipn_cfg = DIPNConfig()
        params = init_net_params(jax.random.key(0), gn_cfg, dipn_cfg, o)
    gn_cfg, dipn_cfg = (dataclasses.replace(c, dtype=args.dtype) for c in (gn_cfg, dipn_cfg))
    nets = make_net_fns(gn_cfg, dipn_cfg, gn_rotation_batch=args.gn_rotation_batch or None)
    obs, active = planned_scene(o, args.compact_slots)  # target = slot 0
    iters = args.real_iterations or args.iterations
    # random networks: force the search to run and to expand (no grasp, no early terminal)
    hp = PlannerHParams.vft(grasp_q_threshold=1e9, search=SearchHParams.vft(terminal_q=1e9))
    rows = PrintedRows()
    for b, (mode, m, bs) in [(b, m) for b in args.real_batch_sizes for m in _score_modes(args)]:
        cfg = SearchConfig(num_iterations=iters, max_depth=args.max_depth, rollout=args.rollout,
                           score_children=mode, rollout_candidates=m, batch_scores=bs)
        plan = make_vft_planner(nets, args.num_candidates, cfg, candidate_batch=args.candidate_batch or None)
        if b == 1:  # unbatched: the search's lax.conds skip what they guard
            fn = jax.jit(plan)
            inputs = (params, jax.random.key(2), obs, active, 0, hp)
        else:
            obs_b = jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), obs)
            act_b = jnp.broadcast_to(active, (b, o))
            keys = jax.random.split(jax.random.key(2), b)
            fn = jax.jit(jax.vmap(plan, in_axes=(None, 0, 0, 0, None, None)))
            inputs = (params, keys, obs_b, act_b, 0, hp)
        t0 = time.perf_counter()
        compiled = fn.lower(*inputs).compile()  # ahead of time: compile time and XLA's memory plan
        compile_s = time.perf_counter() - t0
        mem = _temp_bytes(compiled)
        # printed before the first decision runs, so a run cut short still says how far it got
        print(f"# compiled batch {b} ({_mode_label(mode, m, bs)}) in {compile_s:.1f} s"
              + (f", XLA scratch {mem / b / 2**20:.0f} MiB per episode" if mem else ""), flush=True)
        first, t, _ = _time(compiled, *inputs, repeats=args.real_repeats)
        calls = _expand_calls(cfg)
        rows.append(dict(
            nets=f"gn:{args.gn_preset}+dipn" + ("" if args.dtype == "float32" else f" {args.dtype}")
            + (f" chunk {args.candidate_batch}" if args.candidate_batch else "")
            + (f" rot {args.gn_rotation_batch}" if args.gn_rotation_batch else ""),
            batch=b, iterations=iters, K=args.num_candidates, O=int(active.shape[0]),
            rollout=cfg.rollout, score_children=_mode_label(mode, m, bs),
            reward_states=_reward_states(cfg, args.num_candidates),
            compile_s=compile_s + first - t, time_per_decision_s=t, decisions_per_s=b / t,
            expand_calls=calls, child_evals_per_s=calls * args.num_candidates * b / t,
            temp_mib_per_episode=mem / b / 2**20 if mem else float("nan"),
            tree_nodes=cfg.num_nodes, bytes_per_node=float("nan"), tree_mb=float("nan"),
            expand_time_s=float("nan"), network_share=float("nan"), stub_mflop_per_expand=float("nan"),
        ))
    return list(rows)


def main(args: BenchArgs) -> dict:
    dev = jax.devices()[0]
    header = dict(device=f"{dev.platform}:{getattr(dev, 'device_kind', '?')}", jax=jax.__version__,
                  host=platform.node(), args=dataclasses.asdict(args))
    rows = bench_stub(args)
    if args.real_nets:
        rows += bench_real(args)
    cols = [("nets", "{}"), ("batch", "{}"), ("iterations", "{}"), ("K", "{}"), ("rollout", "{}"),
            ("score_children", "{}"), ("reward_states", "{}"),
            ("compile_s", "{:.1f}"), ("time_per_decision_s", "{:.4f}"), ("decisions_per_s", "{:.1f}"),
            ("child_evals_per_s", "{:.3g}"), ("temp_mib_per_episode", "{:.0f}"), ("bytes_per_node", "{:.0f}"),
            ("tree_mb", "{:.1f}"),
            ("network_share", "{:.2f}")]
    print(f"# device {header['device']}, jax {header['jax']}")
    print(" | ".join(c for c, _ in cols))
    for r in rows:
        print(" | ".join(f.format(r[c]) for c, f in cols))
    result = dict(header, rows=rows)
    emit(result, args.json)
    return result


if __name__ == "__main__":
    main(tyro.cli(BenchArgs))
