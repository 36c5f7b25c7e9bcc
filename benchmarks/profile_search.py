"""Where a batched VFT decision's time goes: each piece of the search model timed alone.

Not a test. The VFT search (``search.vft.run_search``, rollout "random", score_children
"visited", roll-out picks of m) calls three model functions of ``search.planners.make_vft_model``
per iteration: one ``propose`` (K children: the node's image, its push candidates, DIPN on K,
K child images), max_depth - 2 ``pick``s of m, and max_depth ``score``s (one image, the GN map
over all rotations, the target's post-processing). Each of them, and each of its pieces, is
compiled here for B episodes at once (``vmap``, as ``bench_search.py`` batches the planner) and
timed; times per call are multiplied by the calls in one decision and set beside the whole
decision, timed the same way (``--decision``), so the rest is the tree's own work.

    python benchmarks/profile_search.py --batch-sizes 1 4                      # the 2-core CPU
    python benchmarks/profile_search.py --batch-sizes 256 --candidate-batch 4 --gn-rotation-batch 2 \\
        --decision --json profile_search.json                                  # one GPU

The shipped nets (nets/weights), float32 unless ``--dtype bfloat16``; the scene is
``bench_common.planned_scene`` (8 objects, on their 8 slots of 16 unless ``--no-compact-slots``) with
node states a few millimetres from the root's, so every
image is imagined (not the root's image passed through).
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import tyro
from bench_common import emit, machine_info, machine_line, planned_scene, shipped_nets


@dataclasses.dataclass(frozen=True)
class ProfileArgs:
    batch_sizes: tuple[int, ...] = (1, 4)  # episodes planning at once
    iterations: int = 150  # VFT's budget: calls per decision follow it
    max_depth: int = 4
    num_candidates: int = 64  # K
    rollout_candidates: int = 8  # m
    num_slots: int = 16
    # plan on the occupied slots only (search/slots.py, as evaluate.py does): the scene's 8 objects' slots
    # of num_slots, relabelled; --no-compact-slots plans on all num_slots
    compact_slots: bool = True
    candidate_batch: int = 0  # children per chunk of an expansion (0 = all K at once)
    gn_rotation_batch: int = 0  # GN rotations per pass (0 = all at once)
    dtype: str = "float32"
    weights: str = "auto"  # the shipped nets, or a checkpoint folder for one of them (evaluate.py --weights)
    stem_impl: str = "conv"  # GN's and DIPN's 7x7/2 stems: "conv" or "space_to_depth" (same weights and result)
    gn_window_px: int = 0  # score children with the GN on this square around the target (0 = whole frames)
    window_scores: bool = True  # with the window: children's best Q from the window's maps alone (False: whole maps)
    dense_parts: int = 0  # SearchConfig.dense_parts: the episodes that need a guarded call, in chunks of B / this
    lazy_expand: bool = False  # SearchConfig.lazy_expand: a node's children proposed when first selected
    vft_terminal: bool = False  # VFT's terminal threshold (SearchHParams.vft()); default: no node ends on its Q
    repeats: int = 3  # timed calls after the first (the median is kept)
    decision: bool = False  # also time one whole decision at each batch size
    pieces: bool = True  # time each model call and piece (--no-pieces with --decision: the decision alone)
    batch_scores: bool = False  # SearchConfig.batch_scores: one score call per iteration on max_depth states
    json: str | None = None


def calls_per_decision(iterations: int, max_depth: int, batch_scores: bool = False) -> dict[str, int]:
    """Model calls in one decision: the root's and each iteration's expansion, the roll-out picks
    after each expansion's first step, a score for each new node and each roll-out step (with
    ``batch_scores``, one score call per iteration on all of them: ``score_states`` states)."""
    picks = max(max_depth - 2, 0)
    score = iterations if batch_scores else iterations * (picks + 2)
    return dict(propose=iterations + 1, pick=iterations * picks, score=score)


def score_states(max_depth: int, batch_scores: bool) -> int:
    """States one score call scores: the new node and each roll-out step's, or one."""
    return 1 + max(max_depth - 1, 1) if batch_scores else 1


def time_compiled(fn, args, repeats: int) -> tuple[float, float]:
    """(compile s, median s per call of ``repeats`` after a first) of jit(fn)(*args)."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    if repeats == 0:  # a whole decision: say each part as soon as it is known, in case a time limit cuts the rest
        print(f"  compiled in {compile_s:.1f} s", flush=True)
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    if repeats == 0:
        print(f"  the first (untimed) call took {time.perf_counter() - t0:.2f} s", flush=True)
    times = []
    for _ in range(max(repeats, 1)):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return compile_s, float(np.median(times))


def pieces(args: ProfileArgs, nets, params, obs, active, num_rotations: int = 16):
    """{name: (fn(params, keys [B], states [B]) per episode, calls per decision)}; the function is
    written for one episode and vmapped by the caller."""
    from mjx_clutter.push_candidates import sample_push_candidates, vft_config
    from mjx_clutter.types import Obs
    from search.planners import PlannerHParams, _child_q, focus_ref, make_vft_model
    from search.tree import take_node

    hp = PlannerHParams.vft()
    target = jnp.int32(0)
    k, m = args.num_candidates, args.rollout_candidates
    ref = jax.jit(lambda p: focus_ref(nets, p, obs))(params)  # once per decision, not timed here
    model = make_vft_model(nets, obs, active, target, hp, k, vft_config(),
                           candidate_batch=args.candidate_batch or None, ref=ref)
    calls = calls_per_decision(args.iterations, args.max_depth, args.batch_scores)
    n_scored = score_states(args.max_depth, args.batch_scores)
    scored = calls["score"] * n_scored  # states scored per decision (the pieces below time one)
    stack = lambda s: jax.tree.map(lambda y: jnp.stack([y] * n_scored), s)
    no_push = jax.tree.map(lambda x: x * 0, _a_push())
    image = lambda s: nets.imagine_fn(obs, s.delta, s.active)  # batched by the state's deltas
    pushes_of = lambda key, img, s: sample_push_candidates(key, img, s.active, k, vft_config(), no_push,
                                                           jnp.asarray(False), target)[0]

    def own(s):
        """The root image made per episode (+ 0 from its state), so vmap batches what reads it,
        as it batches the search's node images; without this, work on an unbatched image is done once."""
        z = s.delta[0, 0] * 0.0
        return Obs(obs.colour + z.astype(obs.colour.dtype), obs.depth + z, obs.seg + z.astype(obs.seg.dtype))

    def over_k(fn, xs):
        """fn over the leading K axis of xs, ``--candidate-batch`` at a time as the model chunks it."""
        cb = args.candidate_batch
        if not cb or jax.tree.leaves(xs)[0].shape[0] <= cb:
            return fn(xs)
        one = lambda x: jax.tree.map(lambda y: y[0], fn(jax.tree.map(lambda y: y[None], x)))
        return jax.lax.map(one, xs, batch_size=cb)

    def candidates(p, key, s):
        return sample_push_candidates(key, image(s), s.active, k, vft_config(), no_push, jnp.asarray(False),
                                      target)

    def dipn_k(p, key, s):
        return over_k(lambda pu: nets.push_predict_fn(p, own(s), s.active, pu), pushes_of(key, obs, s))

    def child_images_k(p, key, s):
        deltas = s.delta[None] + jnp.zeros((k,) + s.delta.shape)
        count = lambda dd: jnp.sum(jax.vmap(lambda d: nets.imagine_fn(own(s), d, s.active))(dd).seg == 1, axis=(1, 2))
        return over_k(count, deltas)

    def child_counts_k(p, key, s):  # what propose and pick run instead of child_images_k (NetFns.target_pixels_fn)
        deltas = s.delta[None] + jnp.zeros((k,) + s.delta.shape)
        return over_k(jax.vmap(lambda d: nets.target_pixels_fn(own(s), d, s.active, target)), deltas)

    def dipn_m(p, key, s):
        return nets.push_predict_fn(p, own(s), s.active, take_node(pushes_of(key, obs, s), jnp.arange(m)))

    def gn_map(p, key, s):
        return nets.grasp_q_fn(p, own(s))

    def gn_window(p, key, s):  # what the search reads: the window's maps alone where it has them
        if nets.focused_window_fn is not None:
            return nets.focused_window_fn(p, own(s), target, ref)[0]
        return nets.focused_q_fn(p, own(s), target, ref)

    def target_q(p, key, s):
        q = jnp.zeros((num_rotations,) + obs.depth.shape, jnp.float32) + s.delta[0, 0]
        return nets.target_q_fn(q, own(s), target).max()

    def score_whole(p, key, s):
        one = jax.tree.map(lambda x: x[None], image(s))
        return _child_q(nets, p, one, target, True, ref)[0][0]

    return {
        "propose (whole)": (lambda p, key, s: model.propose(p, key, s, no_push, jnp.asarray(False)),
                            calls["propose"]),
        f"pick, m = {m} (whole)": (lambda p, key, s: model.pick(p, key, jax.random.fold_in(key, 1), s, no_push,
                                                                jnp.asarray(False), m), calls["pick"]),
        ("score (whole)" if n_scored == 1 else f"score x {n_scored} states (whole)"): (
            lambda p, key, s: jax.vmap(lambda x: model.score(p, x))(stack(s)), calls["score"]),
        "  node image (imagine 1)": (lambda p, key, s: image(s), calls["propose"] + calls["pick"] + scored),
        "  push candidates (image + sampling)": (candidates, calls["propose"] + calls["pick"]),
        f"  DIPN, K = {k}": (dipn_k, calls["propose"]),
        f"  child images, K = {k}": (child_images_k, calls["propose"] if nets.target_pixels_fn is None else 0),
        **({} if nets.target_pixels_fn is None else
           {f"  child target counts, K = {k} (window)": (child_counts_k, calls["propose"])}),
        f"  DIPN, m = {m}": (dipn_m, calls["pick"]),
        "  GN map, all rotations": (gn_map, scored if nets.focused_q_fn is None else 1),
        **({} if nets.focused_q_fn is None else
           {f"  GN on the target window ({args.gn_window_px} px) + target": (gn_window, scored)}),
        "  target post-processing": (target_q, scored),
        "  score path: image + GN + target": (score_whole, scored),
    }


def _a_push():
    from mjx_clutter.types import PushAction

    return PushAction.make(jnp.zeros(2), jnp.float32(0.0), jnp.float32(0.074))


def states(active, b: int, key) -> object:
    """[B] PoseDeltaStates a few mm and a few degrees from the root (so images are imagined)."""
    from search.planners import PoseDeltaState

    d = jax.random.uniform(key, (b,) + active.shape + (3,), minval=-1.0, maxval=1.0) * jnp.array([3e-3, 3e-3, 0.05])
    return PoseDeltaState(jnp.where(active[None, :, None], d, 0.0), jnp.broadcast_to(active, (b,) + active.shape))


def whole_decision(args: ProfileArgs, nets, params, obs, active, b: int) -> tuple[float, float]:
    """(compile s, s) of one decision of B episodes, as ``bench_search.py`` times it."""
    return time_compiled(*decision_program(args, nets, params, obs, active, b), repeats=0)


def decision_program(args, nets, params, obs, active, b: int) -> tuple:
    """(fn, inputs) of one whole decision of B episodes; ``args`` names the search's sizes
    (iterations, max_depth, num_candidates, rollout_candidates, candidate_batch, batch_scores)."""
    from search.planners import PlannerHParams, make_vft_planner
    from search.tree import SearchConfig, SearchHParams

    cfg = SearchConfig(num_iterations=args.iterations, max_depth=args.max_depth, rollout="random",
                       score_children="visited", rollout_candidates=args.rollout_candidates,
                       batch_scores=args.batch_scores, dense_parts=args.dense_parts,
                       lazy_expand=args.lazy_expand)
    plan = make_vft_planner(nets, args.num_candidates, cfg, candidate_batch=args.candidate_batch or None)
    # the root always searches; its nodes end on a good enough Q only with vft_terminal (else all 150
    # iterations make a node and a full roll-out: the most work a decision can take)
    terminal = {} if args.vft_terminal else dict(terminal_q=1e9)
    hp = PlannerHParams.vft(grasp_q_threshold=1e9, search=SearchHParams.vft(**terminal))
    if b == 1:  # unbatched, as bench_search.py times one episode: its guards skip what they guard
        return plan, (params, jax.random.key(2), obs, active, 0, hp)
    bcast = lambda x: jnp.broadcast_to(x, (b,) + x.shape)
    fn = jax.vmap(plan, in_axes=(None, 0, 0, 0, None, None))
    return fn, (params, jax.random.split(jax.random.key(2), b), jax.tree.map(bcast, obs), bcast(active), 0, hp)


def main(args: ProfileArgs) -> dict:
    from search.models import make_net_fns

    params, gn_cfg, dipn_cfg = shipped_nets("profile_search", args.weights)
    gn_cfg, dipn_cfg = (dataclasses.replace(c, dtype=args.dtype, stem_impl=args.stem_impl) for c in (gn_cfg, dipn_cfg))
    nets = make_net_fns(gn_cfg, dipn_cfg, gn_rotation_batch=args.gn_rotation_batch or None,
                        gn_window_px=args.gn_window_px or None, window_scores=args.window_scores)
    obs, active = planned_scene(args.num_slots, args.compact_slots)  # the pieces and the decision alike
    table = pieces(args, nets, params, obs, active, gn_cfg.num_rotations)
    info = machine_info()
    nets_name = "shipped nets" if args.weights == "auto" else f"--weights {args.weights}"
    what = (f"{nets_name}, {args.dtype}; {args.iterations} iterations, K = {args.num_candidates}, "
            f"m = {args.rollout_candidates}, depth {args.max_depth}, candidate batch {args.candidate_batch or 'all'}, "
            f"GN rotations per pass {args.gn_rotation_batch or 'all'}, stems {args.stem_impl}"
            + (f", GN on a {args.gn_window_px} px window" if args.gn_window_px else "")
            + (", scores batched per iteration" if args.batch_scores else "")
            + ("" if args.window_scores or not args.gn_window_px else ", whole maps for the window's scores")
            + (f", dense parts {args.dense_parts}" if args.dense_parts else "")
            + (", lazy expansion" if args.lazy_expand else "")
            + (", VFT's terminal Q" if args.vft_terminal else "")
            + f"; planned on {active.shape[0]} of {args.num_slots} slots")
    print(machine_line(info, what), flush=True)
    rows = []
    for b in args.batch_sizes:
        keys = jax.random.split(jax.random.key(0), b)
        st = states(active, b, jax.random.key(1))
        whole = 0.0
        print(f"\n## {b} episode(s) at once\n{'piece':40} {'compile s':>9} {'ms per call':>12} {'calls':>6} "
              f"{'s per decision':>15}", flush=True)
        batch_rows = []
        for name, (fn, n) in (table.items() if args.pieces else ()):
            c, t = time_compiled(jax.vmap(fn, in_axes=(None, 0, 0)), (params, keys, st), args.repeats)
            r = dict(batch=b, piece=name.strip(), part=name.startswith("  "), compile_s=c, ms_per_call=t * 1e3,
                     calls_per_decision=n, s_per_decision=t * n)
            if not r["part"]:
                whole += r["s_per_decision"]
            batch_rows.append(r)
            print(f"{name:40} {c:9.1f} {t * 1e3:12.2f} {n:6d} {t * n:15.2f}", flush=True)
        if args.pieces:
            for r in batch_rows:
                r["share_of_model"] = r["s_per_decision"] / whole
            rows += batch_rows
            shares = ", ".join(f"{r['piece']} {r['share_of_model']:.0%}" for r in batch_rows if not r["part"])
            print(f"{'the three model calls together':40} {'':9} {'':12} {'':6} {whole:15.2f}   ({shares})", flush=True)
        if args.decision:
            c, t = whole_decision(args, nets, params, obs, active, b)
            ratio = t / whole if whole else float("nan")
            rows.append(dict(batch=b, piece="whole decision", part=False, compile_s=c, ms_per_call=t * 1e3,
                             calls_per_decision=1, s_per_decision=t, share_of_model=ratio))
            print(f"{'whole decision (search included)':40} {c:9.1f} {t * 1e3:12.1f} {1:6d} {t:15.2f} "
                  + (f"{ratio:6.2f}x the model calls; " if whole else "") + f"{b / t:.3f} decisions/s", flush=True)
    res = dict(info, args=dataclasses.asdict(args), rows=rows)
    emit(res, args.json)
    return res


if __name__ == "__main__":
    main(tyro.cli(ProfileArgs))
