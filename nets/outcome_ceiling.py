"""How predictable are the recorded outcomes? The physics' own ceiling on the DIPN and GN metrics.

Samples of a push or grasp dataset are run again in the C engine from their recorded poses (at
rest: the settled scene's last velocities are not stored), once as recorded ("replay") and once per
perturbation, and each perturbed outcome is scored as if it
were a prediction of the recorded one, with the metrics ``train.py`` and ``nets.score`` report:

* push data: the push start moved sideways (perpendicular to the push) by e mm, or the push
  turned by d degrees; scored with ``nets.metrics.dipn_metrics`` (moved objects: > 5 mm or > 5 deg);
* grasp data: the grasp centre moved by e mm in a random direction, or the jaws turned by d
  degrees; scored as grasp-outcome accuracy (the rerun's success against the recorded one).

The nets see the scene as 2 mm pixels, so they cannot tell apart actions that differ by a fraction
of a pixel. Where such actions end differently, no predictor is right about both, so the scores
bound what a net can reach on this data (roughly: a predictor of the most likely outcome can do a
little better than one perturbed run).

    python -m nets.outcome_ceiling --data data/push --samples 512 --json runs/push_ceiling.json
    python -m nets.outcome_ceiling --data data/grasp_mixed_test --all --samples 512
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mjx_clutter import geometry
from mjx_clutter.datagen import primitive_config
from mjx_clutter.dataset import SPLIT_BY
from mjx_clutter.sim_cpu import CpuBackend
from mjx_clutter.state import Scene, scene_to_state
from mjx_clutter.types import GraspAction, PushAction
from mjx_clutter.world import dataset_world
from nets.metrics import dipn_metrics

# (name, offset of the action in mm, turn of the action in degrees)
DEFAULT_CONDITIONS = (("replay", 0.0, 0.0), ("offset 0.5 mm", 0.5, 0.0), ("offset 1 mm", 1.0, 0.0),
                      ("offset 2 mm", 2.0, 0.0), ("turn 0.5 deg", 0.0, 0.5), ("turn 1 deg", 0.0, 1.0))
PUSH_KEYS = ("moved_within_both", "moved_pos_err_mm", "moved_rot_err_deg", "within_both", "num_moved")
GRASP_KEYS = ("accuracy", "recorded_success_rate", "rerun_success_rate", "lost_successes", "new_successes")


def states_from_samples(world, raw: dict):
    """Recorded pre-action states: raw["qpos_before"] [B, O, 7], "active", "colour" -> SimState [B]."""
    q = jnp.asarray(raw["qpos_before"], jnp.float32)
    scene = Scene(pos_m=q[..., :3], quat=q[..., 3:7], active=jnp.asarray(raw["active"]),
                  colour=jnp.asarray(raw["colour"]), target=jnp.full(q.shape[:1], -1, jnp.int32))
    return jax.vmap(lambda s: scene_to_state(world, s))(scene)


def perturbed_pushes(raw: dict, offset_mm: float, turn_deg: float, sign: np.ndarray) -> PushAction:
    """The recorded pushes with the start moved sign * offset_mm to the push's left and the
    direction turned by sign * turn_deg (sign [B] of +-1)."""
    ang = np.asarray(raw["push_angle_rad"], np.float64)
    left = np.stack([-np.sin(ang), np.cos(ang)], -1)
    start = np.asarray(raw["push_start_xy_m"], np.float64) + (sign * offset_mm * 1e-3)[:, None] * left
    return PushAction.make(start, ang + sign * math.radians(turn_deg),
                           np.asarray(raw["push_length_m"]), np.asarray(raw["push_z_m"]))


def perturbed_grasps(raw: dict, offset_mm: float, turn_deg: float, direction_rad: np.ndarray,
                     sign: np.ndarray) -> GraspAction:
    """The recorded grasps (pixel centre, rotation k * 22.5 deg, finger height) with the centre moved
    offset_mm along direction_rad [B] and the jaws turned by sign * turn_deg."""
    xy = np.asarray(geometry.pixel_to_world(np.asarray(raw["grasp_pixel"], np.int32)), np.float64)
    xy = xy + offset_mm * 1e-3 * np.stack([np.cos(direction_rad), np.sin(direction_rad)], -1)
    ang = np.asarray(raw["grasp_rotation"], np.float64) * math.pi / 8 + sign * math.radians(turn_deg)
    return GraspAction.make(xy, ang, np.asarray(raw["grasp_z_m"], np.float32))


def _push_row(engine, world, raw, off, turn, sign, batch) -> dict:
    from nets.training import push_targets  # the deltas the DIPN is trained on and scored against

    after = []
    for lo in range(0, len(sign), batch):
        part = {k: v[lo: lo + batch] for k, v in raw.items()}
        moved = engine.push(states_from_samples(world, part), perturbed_pushes(part, off, turn, sign[lo: lo + batch]))
        after.append(np.asarray(moved.poses()))
    rerun = push_targets(dict(pose_after=np.concatenate(after), pose_before=raw["pose_before"]))
    m = dipn_metrics(rerun, push_targets(raw), jnp.asarray(raw["active"]))
    return {k: float(m[k]) for k in PUSH_KEYS}


def _grasp_row(engine, world, raw, off, turn, sign, direction, batch) -> dict:
    got = []
    for lo in range(0, len(sign), batch):
        part = {k: v[lo: lo + batch] for k, v in raw.items()}
        action = perturbed_grasps(part, off, turn, direction[lo: lo + batch], sign[lo: lo + batch])
        _, success, _ = engine.grasp(states_from_samples(world, part), action)
        got.append(np.asarray(success, bool))
    rerun, recorded = np.concatenate(got), np.asarray(raw["success"], bool)
    return dict(accuracy=float(np.mean(rerun == recorded)), recorded_success_rate=float(recorded.mean()),
                rerun_success_rate=float(rerun.mean()), lost_successes=int(np.sum(recorded & ~rerun)),
                new_successes=int(np.sum(~recorded & rerun)))


def ceiling(folder: str, *, samples: int = 512, holdout_fraction: float = 0.1, split_seed: int = 0,
            split_by: str = "scene", all_samples: bool = False, conditions=DEFAULT_CONDITIONS, batch: int = 64,
            nthread: int | None = None, seed: int = 0, log=print) -> dict:
    """Scores of re-simulated actions against the recorded outcomes, per condition.

    Uses the held-out split ``train.py`` uses (same fraction, seed and ``split_by``), its first ``samples``, or
    the first ``samples`` of the folder with ``all_samples``. Returns {"kind", "samples",
    "conditions": [{name, offset_mm, turn_deg, seconds, <PUSH_KEYS or GRASP_KEYS>}]}.
    """
    from mjx_clutter.dataset import Dataset

    ds = Dataset(folder)
    kind = ds.manifest.get("kind")
    if kind not in ("push", "grasp"):
        raise ValueError(f"{folder}: a push or grasp dataset is needed (kind {kind!r})")
    idx = np.arange(len(ds)) if all_samples else ds.split(holdout_fraction, split_seed, split_by)[1]
    idx = np.sort(idx[:samples])
    if len(idx) == 0:
        raise ValueError(f"{folder}: no samples to re-run (holdout fraction {holdout_fraction})")
    world, prim = dataset_world(ds.manifest), primitive_config(ds.manifest["config"])
    engine = CpuBackend(world, prim, nthread)
    raw = ds.gather(idx)
    rng = np.random.default_rng(seed)
    sign = np.where(rng.random(len(idx)) < 0.5, -1.0, 1.0)
    direction = rng.uniform(-math.pi, math.pi, len(idx))
    rows = []
    try:
        for name, off, turn in conditions:
            t0 = time.perf_counter()
            if kind == "push":
                scores = _push_row(engine, world, raw, off, turn, sign, batch)
            else:
                scores = _grasp_row(engine, world, raw, off, turn, sign, direction, batch)
            row = dict(name=name, offset_mm=off, turn_deg=turn, seconds=round(time.perf_counter() - t0, 1), **scores)
            rows.append(row)
            if log is not None:
                head = (f"moved within 1 cm and 10 deg {100 * row['moved_within_both']:5.1f} %" if kind == "push"
                        else f"same grasp outcome {100 * row['accuracy']:5.1f} %")
                log(f"{name:>14}: {head}, {row['seconds']} s")
    finally:
        engine.close()
    return dict(folder=folder, kind=kind, samples=int(len(idx)), all_samples=all_samples,
                holdout_fraction=holdout_fraction, split_seed=split_seed, conditions=rows)


def format_table(res: dict) -> str:
    which = "samples" if res["all_samples"] else "held-out samples"
    lines = [f"{res['samples']} {which} of {res['folder']} ({res['kind']}), re-run in the C engine; "
             "scored against the recorded outcomes"]
    if res["kind"] == "push":
        lines += ["| condition | moved objects within 1 cm and 10 deg | moved: mean position error (mm) | "
                  "moved: mean abs yaw error (deg) | all objects within both |", "|---|---|---|---|---|"]
        lines += [f"| {r['name']} | {100 * r['moved_within_both']:.1f} % | {r['moved_pos_err_mm']:.2f} | "
                  f"{r['moved_rot_err_deg']:.2f} | {100 * r['within_both']:.1f} % |" for r in res["conditions"]]
    else:
        lines += ["| condition | same outcome (accuracy) | success: recorded / re-run | successes lost / new |",
                  "|---|---|---|---|"]
        lines += [f"| {r['name']} | {100 * r['accuracy']:.1f} % | {100 * r['recorded_success_rate']:.1f} % / "
                  f"{100 * r['rerun_success_rate']:.1f} % | {r['lost_successes']} / {r['new_successes']} |"
                  for r in res["conditions"]]
    return "\n".join(lines)


def _condition(text: str) -> tuple[str, float, float]:
    try:
        off, turn = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected OFFSET_MM,TURN_DEG, e.g. 1,0") from None
    return (f"offset {off:g} mm, turn {turn:g} deg", off, turn)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m nets.outcome_ceiling", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="a push or grasp dataset folder (python -m mjx_clutter.datagen)")
    ap.add_argument("--samples", type=int, default=512, help="at most this many samples")
    ap.add_argument("--all", action="store_true", help="the folder's first samples, not its held-out split")
    ap.add_argument("--holdout-fraction", type=float, default=0.1)
    ap.add_argument("--split-seed", type=int, default=0)
    ap.add_argument("--split-by", choices=SPLIT_BY, default="scene",
                    help="the held-out split: whole scenes (train.py's default) or sample indices")
    ap.add_argument("--condition", type=_condition, action="append",
                    help="OFFSET_MM,TURN_DEG (repeatable); default: replay, offsets 0.5/1/2 mm, turns 0.5/1 deg")
    ap.add_argument("--batch", type=int, default=64, help="actions per C-engine call")
    ap.add_argument("--threads", type=int, default=None, help="C-engine threads (default: all cores)")
    ap.add_argument("--json", help="also write the rows to this JSON file")
    a = ap.parse_args(argv)
    try:
        res = ceiling(a.data, samples=a.samples, holdout_fraction=a.holdout_fraction, split_seed=a.split_seed,
                      split_by=a.split_by, all_samples=a.all, conditions=tuple(a.condition or DEFAULT_CONDITIONS),
                      batch=a.batch, nthread=a.threads)
    except (ValueError, FileNotFoundError) as e:
        raise SystemExit(f"error: {e}") from None
    print(format_table(res))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")
    return res


if __name__ == "__main__":
    main(sys.argv[1:])
