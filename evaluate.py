"""Evaluate planners on benchmark or random scenes: batched episodes, the papers' metrics and tables.

    python evaluate.py --scenes vft-hard --task retrieval --planner vft --runs 30 --out runs/x --engine mjx
    python evaluate.py --preset demo                      # CPU: 3 VFT simple cases x 2 runs, small search
    python evaluate.py --scenes dipn-hard --planner dipn --engine mjx      # clutter removal (task auto)
    python evaluate.py --scenes random-30 --random-scenes 10 --planner dipn
    python evaluate.py --scenes my_cases/ --task retrieval --pool vft      # any scene file or folder
    python evaluate.py --scenes vft-simple --sweep.search-c 1 2 4 --sweep.discount 0.6 0.8
    python evaluate.py --scenes vft-simple --sweep.planner vft one-step --sweep.iterations 50 150

Scene sets (``--scenes``): vft-simple (10, VFT Table I), vft-hard (22, Table II), dipn-hard (10),
vpg-hard (11), gopg (10, go-PG's goal objects), random-30 (``--random-scenes`` seeded random drops of
``--random-objects`` 30 objects on the dipn pool, settled, with objects shed over the workspace edge dropped again),
or a scene file / folder of ``*.txt`` files.
``--task auto`` picks retrieval when every case has a target (VFT files, go-PG, ``# target N``),
else removal. ``--planner auto`` picks vft for retrieval, dipn for removal; others: vft-oracle
(VFT with the MJX simulator as the transition model; GPU), one-step (VFT's DIPN baseline),
grasp-only, random-push.

Episodes end on success (target grasped / table empty), more than 10 consecutive failures (failed
grasp, or a push moving no object by > 1 cm / 10 deg), the target leaving the view, bad physics, or
the action cap (retrieval 20 actions, removal 2 N + 10; ``--termination.max-actions`` overrides
both). Runs differ by the planner key and a <= 1 mm / 1 deg initial-pose jitter before settling
(``--jitter-m``, ``--jitter-rad``); ``--seed`` fixes everything.

Engines: ``--engine cpu`` (MuJoCo C; each primitive runs only on the episodes that chose it) or
``--engine mjx`` (both primitives on the whole batch, then selected). Networks: ``--weights auto``
(nets/weights/ when shipped, else random init), ``random``, or a checkpoint path (one GN or DIPN
checkpoint, or a folder with gn/ and dipn/); ``--nets stub`` uses the heuristic stand-ins of
search/testing.py; ``--net-size tiny`` makes randomly initialised nets small.

Sweeps: the traced floats of ``--sweep.*`` (grasp-q-threshold, push-sum-ratio, push-min-q,
min-target-px, workspace-margin-m, search-c, discount, discount-cons-shallow, discount-cons-deep,
terminal-q) form a grid evaluated as ONE program: each grid point's episodes are more episodes of
the batch, with that point's values (an ended episode is skipped like any other); static choices
(``--sweep.planner``, ``--sweep.iterations``, ``--sweep.num-candidates``, ``--sweep.max-depth``) loop in
Python. One table row per grid point.

Output under ``--out``: results.json (per case and total: completion, grasp_success,
action_efficiency, num_actions, planning_s_per_decision; fractions in [0, 1]; the paper's numbers;
per-episode records; the config), results.md (the same as tables, paper rows side by side),
strips/<case>.png and videos/<case>.mp4 for the first run of each case. Stopped by Ctrl-C or SIGTERM
while the episodes run, it drops the step in progress, writes the episodes that had ended (``"interrupted"``
in results.json says how many; the rest are "running") and exits with status 130. The same command
with ``--resume`` then runs only those episodes and writes the results of the whole evaluation. Metric definitions:
search/episode_metrics.py. Presets: ``--preset demo`` (other flags still override it).
"""

from __future__ import annotations

import sys

import tyro


def _preset_from_argv(argv: list[str]) -> str:
    for i, a in enumerate(argv):
        if a == "--preset" and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith("--preset="):
            return a.split("=", 1)[1]
    return "none"


def main(argv: list[str] | None = None) -> dict:
    from search.evaluation import PRESETS, EvalConfig, evaluate

    argv = sys.argv[1:] if argv is None else argv
    name = _preset_from_argv(argv)
    if name not in PRESETS:
        raise SystemExit(f"--preset {name!r}: expected one of {sorted(PRESETS)}")
    cfg = tyro.cli(EvalConfig, default=PRESETS[name](), args=argv, description=__doc__)
    from mjx_clutter.compile_cache import enable_compile_cache

    enable_compile_cache()  # a rerun reads its compiled programs back (not the planner: a host callback)
    try:
        results = evaluate(cfg)
    except (ValueError, FileNotFoundError) as e:
        raise SystemExit(f"error: {e}") from None
    except KeyboardInterrupt:
        print("interrupted before the first episode step: nothing written", file=sys.stderr)
        raise SystemExit(130) from None
    if results.get("interrupted"):  # what had ended is written; the exit status still says it was cut
        raise SystemExit(130)
    return results


if __name__ == "__main__":
    main()
