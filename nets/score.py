"""Score a saved GN or DIPN on a dataset: the held-out metrics ``train.py`` logs, for any checkpoint.

    python -m nets.score nets/weights/dipn_cpu --data data/push          # shipped DIPN, held-out split
    python -m nets.score runs/gn-gpu/export/v0 --data data/grasp --eval-samples 2000
    python -m nets.score nets/weights/gn_cpu --data other/grasp --all    # every sample of a dataset
    python -m nets.score dipn --data data/push --figure dipn.png         # + predicted-vs-actual pushes

The held-out split is the one training uses (``--holdout-fraction``, ``--split-seed``), so the
numbers are comparable with a run's ``metrics.jsonl``. Each metric is printed next to its baseline
(DIPN: nothing moves; GN: the training majority class / a constant score).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mjx_clutter.dataset import SPLIT_BY
from nets.dipn import DIPNConfig
from nets.gn import GNConfig, with_twin_mean


def load(checkpoint: str) -> tuple[Any, DIPNConfig | GNConfig]:
    """(params, net config) of a ``nets.checkpoint`` folder or a shipped name (``gn``, ``dipn``,
    ``gn_cpu``, ...)."""
    from nets import weights
    from nets.checkpoint import restore_checkpoint

    if checkpoint in weights.DEFAULTS:
        return weights.load_default(checkpoint)
    return restore_checkpoint(checkpoint_path(checkpoint))


def checkpoint_path(checkpoint: str) -> Path:
    """The folder :func:`load` reads for ``checkpoint``."""
    from nets import weights

    if checkpoint in weights.DEFAULTS:
        return weights.path_of(weights.DEFAULTS[checkpoint])
    if not Path(checkpoint).exists() and checkpoint in weights.available():
        return weights.path_of(checkpoint)
    return Path(checkpoint)


def trained_split_by(checkpoint: str) -> str:
    """How the run that exported ``checkpoint`` (a folder or a shipped name) split its folders
    (``nets.training.export_split_by``)."""
    from nets.training import export_split_by

    return export_split_by(checkpoint_path(checkpoint))


HELD_OUT_SAMPLES = 512  # default cap on the held-out split (``--all`` scores every sample unless capped)


def resolve_eval_samples(eval_samples: int | None, all_samples: bool) -> int:
    """How many samples to score: ``eval_samples`` if given, else every one (``all_samples``) or 512."""
    if eval_samples is not None:
        if eval_samples < 1:
            raise ValueError(f"--eval-samples must be >= 1, got {eval_samples}")
        return eval_samples
    return 2**31 - 1 if all_samples else HELD_OUT_SAMPLES


def check_score_args(holdout_fraction: float, eval_batch: int, figure_samples: int = 1) -> None:
    """Raise ValueError for settings :func:`score` cannot use (the checks train.py makes of the same fields)."""
    if not 0.0 <= holdout_fraction < 1.0:
        raise ValueError(f"--holdout-fraction must be in [0, 1), got {holdout_fraction}")
    if eval_batch < 1:
        raise ValueError(f"--batch must be >= 1, got {eval_batch}")
    if figure_samples < 1:
        raise ValueError(f"--figure-samples must be >= 1, got {figure_samples}")


def score(params: Any, net_cfg: DIPNConfig | GNConfig, folder: str, *, holdout_fraction: float = 0.1,
          split_seed: int = 0, split_by: str = "scene", eval_samples: int | None = None, all_samples: bool = False,
          eval_batch: int = 16, figure: str | None = None, figure_samples: int = 8,
          breakdown: bool = False) -> dict:
    """Held-out metrics of ``params`` on the dataset ``folder`` (``nets.training.evaluate`` row).

    split_by: "scene" or "index", as the net's training split its folders (``DataConfig.split_by``):
        another split holds out samples the net trained on.
    all_samples: score every sample of the folder (a dataset the net was not trained on).
    eval_samples: at most this many samples (default: every one with ``all_samples``, else 512).
    figure: also write a PNG of the first ``figure_samples`` scored samples (:func:`figure_tiles`).
    breakdown: also ``res["breakdown"]``: DIPN, the moved objects' scores by true turn and by true
    displacement (:func:`dipn_breakdown`); GN, the success rate by predicted score (:func:`gn_reliability`).
    """
    from nets import training as tr
    from nets.train_data import FolderSource

    check_score_args(holdout_fraction, eval_batch, figure_samples)
    net = "dipn" if isinstance(net_cfg, DIPNConfig) else "gn"
    data = tr.DataConfig(folder=folder, holdout_fraction=holdout_fraction, split_seed=split_seed,
                         split_by=split_by, eval_samples=resolve_eval_samples(eval_samples, all_samples))
    cfg = tr.Config(net=net, **{net: net_cfg}, data=data,
                    train=dataclasses.replace(tr.TrainConfig(), batch_size=1, eval_batch=eval_batch))
    if all_samples:
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(data, eval_folder=folder))
    source = FolderSource(cfg)
    world = tr.world_from_pool(source.pool) if net == "dipn" else None
    eval_fn = tr.make_eval_fn(cfg, world)
    stacked = jax.tree.map(lambda x: x[None], params)
    eval_data = source.eval_data()
    outputs = tr.eval_outputs(cfg, eval_fn, stacked, eval_data)
    row = tr.evaluate(cfg, eval_fn, stacked, eval_data, 1, source.train_positive_rate(), outputs=outputs)[0]
    if figure:
        raw = source.eval_ds.gather(source.eval_idx[:figure_samples])
        write_grid(figure, figure_tiles(cfg, eval_fn, stacked, world, raw))
    res = dict(net=net, folder=folder, samples=int(len(source.eval_idx)),
               split_by="all" if all_samples else split_by, **row)
    if breakdown and net == "dipn":
        pred, target, active = outputs
        names = world.pool.names
        res["breakdown"] = dipn_breakdown(pred[0], target, active, names if len(names) == target.shape[1] else None)
    elif breakdown:
        res["breakdown"] = gn_reliability(outputs[0][0], outputs[1])
    return res


TURN_BINS_DEG = (0, 5, 10, 20, 45, 180)
MOVE_BINS_MM = (0, 10, 30, 50, 1000)


def dipn_breakdown(pred: np.ndarray, target: np.ndarray, active: np.ndarray,
                   names: tuple[str, ...] | None = None, pos_tol_mm: float = 10.0,
                   rot_tol_deg: float = 10.0) -> list[dict]:
    """The moved objects (``metrics.moved_mask``) by true |turn|, by true displacement and (with
    ``names``) by object type: per bin the count and the shares within both tolerances, within the
    yaw one and within the position one.

    pred, target: [N, O, 3] (dx_m, dy_m, dyaw_rad); active [N, O] bool; names [O]: the library
    name of each slot (the pool's ``PoolConfig.names``).
    """
    from nets import metrics

    moved = np.asarray(metrics.moved_mask(jnp.asarray(target), jnp.asarray(active)))
    pos, rot = (np.asarray(x) for x in metrics.pose_errors(jnp.asarray(pred), jnp.asarray(target)))
    true_pos, true_rot = (np.asarray(x) for x in metrics.pose_errors(jnp.zeros_like(jnp.asarray(target)),
                                                                     jnp.asarray(target)))
    bins = []
    for by, value, edges, unit in (("turn", true_rot, TURN_BINS_DEG, "deg"), ("move", true_pos, MOVE_BINS_MM, "mm")):
        for j, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
            last = j == len(edges) - 2  # the last bin takes the rest
            bins.append((by, f"{lo}-{hi} {unit}", (value >= lo) & ((value < hi) | last)))
    if names is not None:
        slot_names = np.asarray(names)
        for name in dict.fromkeys(names):  # pool order, once each
            bins.append(("object", name, np.broadcast_to(slot_names == name, moved.shape)))
    rows = []
    for by, label, in_bin in bins:
        sel = moved & in_bin
        n = int(sel.sum())
        share = (lambda ok: float(ok[sel].mean()) if n else float("nan"))
        rows.append(dict(by=by, bin=label, count=n, within_both=share((pos <= pos_tol_mm) & (rot <= rot_tol_deg)),
                         within_rot=share(rot <= rot_tol_deg), within_pos=share(pos <= pos_tol_mm)))
    return rows


SCORE_BINS = (0.0, 0.3, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


def gn_reliability(scores: np.ndarray, labels: np.ndarray, edges=SCORE_BINS) -> list[dict]:
    """The executed grasps by the GN's predicted score: per bin [lo, hi) (the first also takes
    scores below 0, the last those of 1 and above) the count, the mean score and the share that succeeded. A calibrated
    GN's success share matches its mean score; the planners' grasp thresholds (0.7, 0.8) assume so.

    scores [N], labels [N] bool.
    """
    scores, labels = np.asarray(scores, np.float64).reshape(-1), np.asarray(labels, bool).reshape(-1)
    rows = []
    for j, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        first, last = j == 0, j == len(edges) - 2
        sel = ((scores >= lo) | first) & ((scores < hi) | last)
        n = int(sel.sum())
        rows.append(dict(by="score", bin=f"{lo:.1f}-{hi:.1f}", count=n,
                         mean_score=float(scores[sel].mean()) if n else float("nan"),
                         success=float(labels[sel].mean()) if n else float("nan")))
    return rows


def format_reliability(rows: list[dict]) -> str:
    lines = ["| GN score at the executed grasp | grasps | mean score | succeeded |", "|---|---|---|---|"]
    lines += [f"| {r['bin']} | {r['count']} | {r['mean_score']:.2f} | {100 * r['success']:.1f} % |" for r in rows]
    return "\n".join(lines)


def format_breakdown(rows: list[dict]) -> str:
    lines = ["| moved objects by true | bin | objects | within 1 cm and 10 deg | within 10 deg | within 1 cm |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {r['by']} | {r['bin']} | {r['count']} | {100 * r['within_both']:.1f} % | "
              f"{100 * r['within_rot']:.1f} % | {100 * r['within_pos']:.1f} % |" for r in rows]
    return "\n".join(lines)


def figure_tiles(cfg, eval_fn, stacked: Any, world, raw: dict) -> list[np.ndarray]:
    """One BGR tile per sample of ``raw`` (all dataset fields).

    DIPN: before (push arrow) | physics after | predicted after (objects re-rendered at
    pose_before + predicted delta), captioned with the moved objects' mean position error.
    GN: the observation with the grasp, captioned with the predicted score and the outcome.
    """
    import cv2

    from mjx_clutter import render, view_data
    from nets import metrics
    from nets.train_data import needed_fields
    from nets.training import _pad_batch

    n = len(next(iter(raw.values())))
    fields = {k: raw[k] for k in needed_fields(cfg.net)}
    padded, _ = _pad_batch(fields, max(n, cfg.train.eval_batch))
    out = jax.device_get(eval_fn(stacked, padded))
    tiles = []
    for i in range(n):
        s = {k: v[i] for k, v in raw.items()}
        if cfg.net == "dipn":
            pred, target, vis = out[0][0, i], out[1][i], out[2][i]
            pair = view_data.push_tile(world, s)
            moved = np.asarray(metrics.moved_mask(jnp.asarray(target), jnp.asarray(vis)))
            err = np.asarray(metrics.pose_errors(jnp.asarray(pred), jnp.asarray(target))[0])
            poses = np.asarray(s["pose_before"], np.float32) + pred
            guess = render.render_planar(world, jnp.asarray(poses), s["active"], s["colour"])
            g = view_data._bgr(guess.colour)
            cv2.putText(g, "predicted", (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (200, 200, 200), 1)
            cap = f"moved {int(moved.sum())}: err {err[moved].mean():.0f} mm" if moved.any() else "nothing moved"
            cv2.putText(g, cap, (4, g.shape[0] - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1)
            tiles.append(np.concatenate([pair, np.full((g.shape[0], 2, 3), 90, np.uint8), g], 1))
        else:
            t = view_data.grasp_tile(world, s)
            cv2.putText(t, f"GN {float(out[0][0, i]):.2f}", (4, t.shape[0] - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                        (255, 255, 255), 1)
            tiles.append(t)
    return tiles


def write_grid(path: str, tiles: list[np.ndarray], columns: int = 2) -> None:
    import cv2

    from mjx_clutter.view_data import tile_grid

    if not cv2.imwrite(str(path), tile_grid(tiles, columns)):
        raise OSError(f"could not write {path}")


def format_table(res: dict) -> str:
    """Markdown table: metric | model | baseline."""
    keys = [k for k in res if "baseline_" + k in res]
    how = {"all": "", "scene": " held out by scene", "index": " held out by index"}.get(res.get("split_by", ""), "")
    lines = [f"{res['net'].upper()} on {res['folder']} ({res['samples']} samples{how}"
             + (f", {int(res['num_objects'])} objects, {int(res['num_moved'])} moved)" if res["net"] == "dipn"
                else ")"),
             "", "| metric | model | baseline |", "|---|---|---|"]
    lines += [f"| {k} | {res[k]:.4g} | {res['baseline_' + k]:.4g} |" for k in keys]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m nets.score", description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", help="a nets.checkpoint folder, or a shipped name (gn, dipn, gn_cpu, ...)")
    ap.add_argument("--data", required=True, help="a datagen dataset folder (push data for DIPN, grasp for GN)")
    ap.add_argument("--holdout-fraction", type=float, default=0.1)
    ap.add_argument("--split-seed", type=int, default=0)
    ap.add_argument("--split-by", choices=("auto", *SPLIT_BY), default="auto",
                    help="hold out whole scenes or sample indices (auto: as the checkpoint's training did; "
                         "index for exports that do not say)")
    ap.add_argument("--eval-samples", type=int, default=None,
                    help=f"at most this many samples (default: {HELD_OUT_SAMPLES}; with --all, every one)")
    ap.add_argument("--all", action="store_true", help="score every sample of the folder, not its held-out split")
    ap.add_argument("--batch", type=int, default=16, help="samples per compiled evaluation call")
    ap.add_argument("--json", help="also write the metrics to this JSON file")
    ap.add_argument("--figure", help="also write a PNG of scored samples (DIPN: before | physics | predicted)")
    ap.add_argument("--figure-samples", type=int, default=8)
    ap.add_argument("--breakdown", action="store_true",
                    help="DIPN: also the moved objects' scores by true turn and by true displacement; "
                         "GN: the success rate by predicted score")
    ap.add_argument("--twin-mean", choices=("auto", "on", "off"), default="auto",
                    help="GN: score a grasp as the mean of rotations k and k + R/2 (GNConfig.twin_mean; "
                         "auto: as the checkpoint's config says)")
    ap.add_argument("--dtype", choices=("float32", "bfloat16"), default=None,
                    help="compute dtype of the net (parameters stay float32; default: the checkpoint's)")
    a = ap.parse_args(argv)
    try:
        eval_samples = resolve_eval_samples(a.eval_samples, a.all)
        check_score_args(a.holdout_fraction, a.batch, a.figure_samples)
    except ValueError as e:
        ap.error(str(e))
    from nets.checkpoint import CheckpointError
    from nets.training import TrainError

    try:
        params, net_cfg = load(a.checkpoint)
        if a.twin_mean != "auto":
            if not isinstance(net_cfg, GNConfig):
                ap.error("--twin-mean is for a GN checkpoint")
            net_cfg = with_twin_mean(net_cfg, a.twin_mean)
        if a.dtype is not None:
            net_cfg = dataclasses.replace(net_cfg, dtype=a.dtype)
        split_by = trained_split_by(a.checkpoint) if a.split_by == "auto" else a.split_by
        res = score(params, net_cfg, a.data, holdout_fraction=a.holdout_fraction, split_seed=a.split_seed,
                    split_by=split_by, eval_samples=eval_samples, all_samples=a.all, eval_batch=a.batch,
                    figure=a.figure, figure_samples=a.figure_samples, breakdown=a.breakdown)
    except (CheckpointError, TrainError, FileNotFoundError) as e:
        raise SystemExit(f"error: {e}") from None
    print(format_table(res))
    if "breakdown" in res:
        fmt = format_breakdown if res["net"] == "dipn" else format_reliability
        print("\n" + fmt(res["breakdown"]))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")
    return res


if __name__ == "__main__":
    main(sys.argv[1:])
