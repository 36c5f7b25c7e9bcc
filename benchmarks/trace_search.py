"""Where a whole batched VFT decision's device time goes, by the source line of each XLA op.

Not a test. Compiles one decision of B episodes (as ``profile_search.py --decision`` does), runs
it once, then runs it again under ``jax.profiler.trace`` and sums the device time of every
executed op (GPU kernels; on a CPU the thunks) by its HLO instruction, and each instruction by
the lines of this repository it was traced from (the compiled module's stack frames: e.g.
``_mset@search/vft.py:84 < _write_expansion < ...``). Prints two tables and
writes them as JSON; the trace itself stays in ``--trace-dir``.

    python benchmarks/trace_search.py --batch-size 64 --iterations 50 --json trace_64.json   # one GPU
    python benchmarks/trace_search.py --batch-size 2 --iterations 2                           # a CPU check

The shipped nets (nets/weights), f32, K = 64, m = 8, depth 4, scores batched per iteration,
the target rules windowed; ``--candidate-batch`` / ``--gn-rotation-batch`` / ``--gn-window-px`` as in
profile_search. XLA's GPU command buffers (CUDA graphs) are turned off for the run unless
``--command-buffers``: their ops carry no source (with them on, half of a windowed 64-episode
decision's device time was unattributed on one H200, and the decision took the same 0.53-0.54 s).
"""

from __future__ import annotations

import collections
import dataclasses
import glob
import json
import os
import re
import tempfile
import time

import jax
import tyro
from bench_common import machine_info, machine_line, planned_scene, shipped_nets


@dataclasses.dataclass(frozen=True)
class TraceArgs:
    batch_size: int = 64  # episodes planning at once (1: unbatched, as one episode plans)
    iterations: int = 50  # search iterations in the traced decision
    max_depth: int = 4
    num_candidates: int = 64  # K
    rollout_candidates: int = 8  # m
    num_slots: int = 16
    compact_slots: bool = True  # plan on the scene's 8 occupied slots only, as evaluate.py does (search/slots.py)
    candidate_batch: int = 4  # children per chunk of an expansion (0 = all K at once)
    gn_rotation_batch: int = 2  # GN rotations per pass (0 = all at once)
    gn_window_px: int = 0  # score children with the GN on this square around the target (0 = whole frames)
    window_scores: bool = True  # with the window: children's best Q from the window's maps alone (False: whole maps)
    dense_parts: int = 0  # SearchConfig.dense_parts: the episodes that need a guarded call, in chunks of B / this
    lazy_expand: bool = False  # SearchConfig.lazy_expand: a node's children proposed when first selected
    vft_terminal: bool = False  # VFT's terminal threshold (SearchHParams.vft()); default: no node ends on its Q
    batch_scores: bool = True
    command_buffers: bool = False  # keep XLA's GPU command buffers (their ops are not attributed to sources)
    frames: int = 4  # Python frames of this repository kept per source (innermost first)
    top: int = 30  # rows per table
    trace_dir: str | None = None  # where the trace is written (default: a temporary folder)
    json: str | None = None


def _table(text: str, title: str) -> dict[int, str]:
    """{id: rest of line} of one of the module text's id tables (FileNames, StackFrames, ...)."""
    m = re.search(rf"^{title}\n((?:\d+ .*\n)*)", text, re.M)
    return {int(line.split(" ", 1)[0]): line.split(" ", 1)[1] for line in m.group(1).splitlines()} if m else {}


def op_sources(hlo_text: str, depth: int) -> dict[str, str]:
    """{HLO instruction: where this project's code made it} of a compiled module's text: the
    innermost ``depth`` Python frames in this repository (function@file:line < caller < ...),
    from the module's stack-frame tables (its printed parent ids are 1 + the parent's id, 1 = none)."""
    files = {k: v.strip('"') for k, v in _table(hlo_text, "FileNames").items()}
    funcs = {k: v.strip('"') for k, v in _table(hlo_text, "FunctionNames").items()}
    locs = {k: dict(re.findall(r"(\w+)=(\d+)", v)) for k, v in _table(hlo_text, "FileLocations").items()}
    frames = {k: dict(re.findall(r"(\w+)=(\d+)", v)) for k, v in _table(hlo_text, "StackFrames").items()}
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

    def chain(fid: int) -> str:
        out, seen = [], set()
        while fid in frames and fid not in seen and len(out) < depth:
            seen.add(fid)
            loc = locs.get(int(frames[fid]["file_location_id"]), {})
            path = files.get(int(loc.get("file_name_id", 0)), "")
            if path.startswith(root) and "/.venv/" not in path:
                rel = os.path.relpath(path, root)
                out.append(f"{funcs.get(int(loc.get('function_name_id', 0)), '?')}@{rel}:{loc.get('line', '?')}"
                           if not out else funcs.get(int(loc.get("function_name_id", 0)), "?"))
            fid = int(frames[fid]["parent_frame_id"]) - 1
        return " < ".join(out) or "(outside this repository)"

    out = {}
    for m in re.finditer(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?metadata=\{[^}]*?stack_frame_id=(\d+)", hlo_text, re.M):
        out[m.group(1)] = chain(int(m.group(2)))
    return out


def op_names(hlo_text: str) -> dict[str, str]:
    """{HLO instruction name: op_name metadata (the JAX name stack)} of a compiled module's text."""
    return {m.group(1): m.group(2) for m in re.finditer(
        r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?op_name=\"([^\"]*)\"", hlo_text, re.M)}


def device_events(xplane: str) -> list[tuple[str, float]]:
    """(hlo_op, seconds) of every device op in a trace (the GPU planes, else the CPU thunks)."""
    from jax.profiler import ProfileData

    data = ProfileData.from_file(xplane)
    planes = [p for p in data.planes if p.name.startswith("/device:GPU")] or [
        p for p in data.planes if p.name == "/host:CPU"]
    out = []
    for plane in planes:
        for line in plane.lines:
            n0 = len(out)
            for ev in line.events:
                stats = dict(ev.stats)
                if "hlo_op" in stats:
                    out.append((str(stats["hlo_op"]), ev.duration_ns * 1e-9))
            print(f"trace: {plane.name} / {line.name}: {len(out) - n0} ops", flush=True)
    return out


def decision_fn(args: TraceArgs):
    """(jitted whole decision, its inputs) for B episodes with the shipped nets (profile_search's)."""
    from profile_search import decision_program

    from search.models import make_net_fns

    params, gn_cfg, dipn_cfg = shipped_nets("trace_search")
    nets = make_net_fns(gn_cfg, dipn_cfg, gn_rotation_batch=args.gn_rotation_batch or None,
                        gn_window_px=args.gn_window_px or None, window_scores=args.window_scores)
    obs, active = planned_scene(args.num_slots, args.compact_slots)
    fn, inputs = decision_program(args, nets, params, obs, active, args.batch_size)
    return jax.jit(fn), inputs


def table(rows: list[dict], total: float, key: str, top: int, width: int = 110) -> str:
    lines = [f"{key:{width}} {'ms':>10} {'share':>6} {'ops run':>8}"]
    for r in rows[:top]:
        lines.append(f"{r[key][:width]:{width}} {r['s'] * 1e3:10.1f} {r['s'] / total:6.1%} {r['count']:8d}")
    return "\n".join(lines)


def without_command_buffers() -> None:
    """Turn off XLA's GPU command buffers for this process (before its first device use)."""
    from jax._src import xla_bridge

    if getattr(xla_bridge, "_backends", None):  # the flag is read when the backends start
        raise RuntimeError("without_command_buffers() must run before JAX starts its backends")
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_gpu_enable_command_buffer=").strip()


def main(args: TraceArgs) -> dict:
    if not args.command_buffers:
        without_command_buffers()
    fn, inputs = decision_fn(args)
    t0 = time.perf_counter()
    compiled = fn.lower(*inputs).compile()
    compile_s = time.perf_counter() - t0
    text = compiled.as_text()
    names, sources = op_names(text), op_sources(text, args.frames)
    jax.block_until_ready(compiled(*inputs))
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(*inputs))
    untraced_s = time.perf_counter() - t0
    trace_dir = args.trace_dir or tempfile.mkdtemp(prefix="trace_search_")
    t0 = time.perf_counter()
    with jax.profiler.trace(trace_dir):
        jax.block_until_ready(compiled(*inputs))
    traced_s = time.perf_counter() - t0
    xplanes = sorted(glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True), key=os.path.getmtime)
    if not xplanes:
        raise SystemExit(f"no .xplane.pb written under {trace_dir}")
    events = device_events(xplanes[-1])
    by_op: dict[str, list] = collections.defaultdict(lambda: [0.0, 0])
    for op, s in events:
        by_op[op][0] += s
        by_op[op][1] += 1
    total = sum(v[0] for v in by_op.values()) or float("nan")
    by_group: dict[str, list] = collections.defaultdict(lambda: [0.0, 0])
    for op, (s, n) in by_op.items():
        g = sources.get(op, f"({op.rsplit('.', 1)[0]}: no source)")
        by_group[g][0] += s
        by_group[g][1] += n
    op_rows = sorted(({"hlo_op": op, "source": sources.get(op, ""), "op_name": names.get(op, ""), "s": s, "count": n}
                      for op, (s, n) in by_op.items()), key=lambda r: -r["s"])
    group_rows = sorted(({"source": g, "s": s, "count": n} for g, (s, n) in by_group.items()), key=lambda r: -r["s"])
    info = machine_info()
    print(machine_line(info, f"shipped nets, f32; {args.batch_size} episode(s), {args.iterations} iterations, "
                             f"K = {args.num_candidates}, m = {args.rollout_candidates}, depth {args.max_depth}, "
                             f"candidate batch {args.candidate_batch or 'all'}, GN rotations per pass "
                             f"{args.gn_rotation_batch or 'all'}"
                             + (f", GN on a {args.gn_window_px} px window" if args.gn_window_px else "")
                             + (f", dense parts {args.dense_parts}" if args.dense_parts else "")
                             + (", lazy expansion" if args.lazy_expand else "")
                             + (", VFT's terminal Q" if args.vft_terminal else "")
                             + (", scores batched" if args.batch_scores else "")))
    print(f"compiled in {compile_s:.1f} s; one decision {untraced_s:.2f} s untraced, {traced_s:.2f} s traced; "
          f"device ops {total:.2f} s in {len(events)} ops run ({len(by_op)} distinct)\n")
    print("## by source (this repository's innermost frames)\n" + table(group_rows, total, "source", args.top) + "\n")
    print("## by HLO op\n" + table(op_rows, total, "hlo_op", args.top))
    for r in op_rows[: args.top]:
        print(f"  {r['hlo_op']}: {r['op_name'][-120:]}")
    res = dict(info, args=dataclasses.asdict(args), compile_s=compile_s, decision_s=untraced_s, traced_s=traced_s,
               device_s=total, ops_run=len(events), by_source=group_rows[:200], by_op=op_rows[:200])
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return res


if __name__ == "__main__":
    main(tyro.cli(TraceArgs))
