"""Training GN and DIPN: typed configs, jit-compiled multi-step chunks, vmapped sweeps, resume.

The loop is the brax / purejaxrl hybrid: one jitted function runs ``chunk_steps`` optimiser
steps with ``lax.scan`` for R variants at once (``jax.vmap`` over a leading variant axis of the
train state and of the traced hyper-parameters); a Python loop around it feeds data, logs,
evaluates and checkpoints. A single run is a sweep of R = 1. On the CPU a chunk is instead
``chunk_steps`` calls of one jitted step (``TrainConfig.step_loop``): XLA:CPU runs the nets'
gradients about 5-7x slower inside a loop than in a plain call.

* Static config (shapes, code): ``Config`` (a frozen dataclass in ``nets.train_config``;
  ``train.py`` exposes every field through tyro). Dynamic, vmapped: :class:`HParams` (lr, weight
  decay, loss weights) and the seeds.
* Data (``nets.train_data``): a dataset folder written by ``mjx_clutter.datagen``
  (``data.folder``) or batches made in this process by the datagen generator
  (``data.on_the_fly``). Minibatch ``s`` of a folder is a pure function of (shuffle seed, s),
  so resuming is exact; the on-the-fly stream stores its (generator batch, position) frontier
  in the checkpoint.
* Outputs in ``<out_dir>/<name>/``: ``config.json`` (resolved config), ``metrics.jsonl`` (one row
  per variant and log point, ``variant`` index), ``tb/`` (TensorBoard, if tensorboardX is
  installed), ``checkpoints/{latest,best}/`` (orbax: the stacked train state + ``meta.json``),
  ``export/v<r>/`` (``nets.checkpoint`` files of each variant's final params).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from mjx_clutter.config_diff import resume_differences
from mjx_clutter.types import Obs, PushAction
from nets import dipn as dipn_lib
from nets import gn as gn_lib
from nets import metrics as metrics_lib
from nets.dipn import DIPNConfig
from nets.gn import GNConfig
from nets.parallel import (
    DataParallel,
    ParallelConfig,
    ParallelError,
    host_copy,
    initialize,
    local_copy,
    make_data_parallel,
)
from nets.train_config import Config as Config
from nets.train_config import DataConfig as DataConfig
from nets.train_config import LossConfig as LossConfig
from nets.train_config import SweepConfig as SweepConfig
from nets.train_config import TrainConfig as TrainConfig
from nets.train_config import TrainError as TrainError
from nets.train_data import Prefetcher, make_source

RUN_FORMAT = "mjx-clutter-train"
RUN_VERSION = 1


# Fields that may differ between an interrupted run and its resumption.
_RESUME_FREE = ("resume", "progress", "tensorboard", "export", "parallel")


def validate(cfg: Config) -> None:
    """Raise TrainError for inconsistent settings (before anything is compiled or written)."""
    t = cfg.train
    if cfg.data.on_the_fly == (cfg.data.folder is not None):
        raise TrainError("set exactly one of --data.folder DIR or --data.on-the-fly")
    if cfg.data.extra_folders and cfg.data.folder is None:
        raise TrainError("--data.extra-folders adds to --data.folder; set that too")
    if cfg.data.on_the_fly and cfg.data.eval_folder is not None:
        raise TrainError("--data.eval-folder is the held-out set of --data.folder training; on the fly the "
                         "held-out set is generated (--data.eval-samples): drop one of the two")
    if cfg.train.init_from and len(set(cfg.sweep.seeds)) > 1:
        raise TrainError("--sweep.seeds picks the parameter init, which --train.init-from replaces: every seed "
                         "would train the same copy (sweep lr / weight decay / loss weights instead)")
    if cfg.data.mirror_augment and cfg.net != "dipn":
        raise TrainError("--data.mirror-augment mirrors pushes (DIPN only); the GN has no such augmentation")
    for name in ("steps", "eval_every", "checkpoint_every"):
        v = getattr(t, name)
        if v <= 0 or v % t.chunk_steps:
            raise TrainError(f"--train.{name.replace('_', '-')}={v} must be a positive multiple of "
                             f"--train.chunk-steps={t.chunk_steps}")
    if t.batch_size < 1 or t.eval_batch < 1:
        raise TrainError("--train.batch-size and --train.eval-batch must be >= 1")
    if not 0.0 <= cfg.data.holdout_fraction < 1.0:
        raise TrainError("--data.holdout-fraction must be in [0, 1)")
    if cfg.data.eval_samples < 1:
        raise TrainError(f"--data.eval-samples must be >= 1, got {cfg.data.eval_samples}")
    rates = [cfg.train.lr, *cfg.sweep.lr]
    if min(rates) <= 0:
        raise TrainError(f"--train.lr and --sweep.lr must be > 0, got {rates}")
    decays = [cfg.train.weight_decay, *cfg.sweep.weight_decay]
    if min(decays) < 0:
        raise TrainError(f"--train.weight-decay and --sweep.weight-decay must be >= 0, got {decays}")
    if cfg.net == "gn" and cfg.gn.image_size != 224:
        raise TrainError(f"GN trains on 224 px heightmaps from the datasets; --gn.image-size is "
                         f"{cfg.gn.image_size}")
    sweep_variants(cfg)


# -------------------------------------------------------------------------------- hyper-parameters


@struct.dataclass
class HParams:
    """Traced (sweepable) hyper-parameters; scalars, or [R] for a sweep."""

    lr: jax.Array
    weight_decay: jax.Array
    pos_weight: jax.Array
    rot_weight: jax.Array
    gn_positive_weight: jax.Array


_HP_FIELDS = ("lr", "weight_decay", "pos_weight", "rot_weight", "gn_positive_weight")


def sweep_variants(cfg: Config) -> list[dict]:
    """The R variants as dicts {seed, lr, weight_decay, pos_weight, rot_weight, gn_positive_weight}."""
    base = dict(seed=cfg.train.seed, lr=cfg.train.lr, weight_decay=cfg.train.weight_decay,
                pos_weight=cfg.loss.pos_weight, rot_weight=cfg.loss.rot_weight,
                gn_positive_weight=cfg.loss.gn_positive_weight)
    lists = {"seed": cfg.sweep.seeds, **{k: getattr(cfg.sweep, k) for k in _HP_FIELDS}}
    lists = {k: tuple(v) for k, v in lists.items() if len(v)}
    if not lists:
        return [base]
    if cfg.sweep.zip:
        n = max(len(v) for v in lists.values())
        bad = {k: len(v) for k, v in lists.items() if len(v) not in (1, n)}
        if bad:
            raise TrainError(f"--sweep.zip needs lists of length 1 or {n}; got lengths {bad}")
        return [dict(base, **{k: v[i if len(v) > 1 else 0] for k, v in lists.items()}) for i in range(n)]
    keys = list(lists)
    return [dict(base, **dict(zip(keys, combo))) for combo in itertools.product(*(lists[k] for k in keys))]


def stacked_hparams(variants: list[dict]) -> HParams:
    """[R] float32 HParams of the variants."""
    return HParams(**{k: jnp.asarray([v[k] for v in variants], jnp.float32) for k in _HP_FIELDS})


def lr_factor(step: jax.Array, t: TrainConfig) -> jax.Array:
    """Schedule multiplier of the base lr at optimiser step ``step`` (0-based), traced."""
    s = jnp.asarray(step, jnp.float32)
    w = float(max(t.warmup_steps, 0))
    if t.schedule == "cosine":
        span = max(float(t.steps) - w, 1.0)
        frac = jnp.clip((s - w) / span, 0.0, 1.0)
        main = t.min_lr_factor + (1.0 - t.min_lr_factor) * 0.5 * (1.0 + jnp.cos(jnp.pi * frac))
    elif t.schedule == "step":
        main = t.step_factor ** jnp.floor(s / max(t.step_every, 1))
    else:
        main = jnp.ones_like(s)
    if w > 0:
        warm = t.warmup_factor + (1.0 - t.warmup_factor) * jnp.clip(s / w, 0.0, 1.0)
        main = jnp.where(s < w, warm, main)
    return main


def make_optimizer(t: TrainConfig) -> optax.GradientTransformation:
    """optax transform with ``learning_rate`` and ``weight_decay`` as injected (traced) values."""

    def factory(learning_rate, weight_decay):
        parts = [optax.clip_by_global_norm(t.grad_clip_norm)] if t.grad_clip_norm > 0 else []
        if t.optimizer == "sgd":
            parts += [optax.add_decayed_weights(weight_decay), optax.sgd(learning_rate, t.momentum)]
        elif t.optimizer == "adam":
            parts += [optax.add_decayed_weights(weight_decay), optax.adam(learning_rate)]
        else:
            parts += [optax.adamw(learning_rate, weight_decay=weight_decay)]
        return optax.chain(*parts)

    return optax.inject_hyperparams(factory)(learning_rate=t.lr, weight_decay=t.weight_decay)


# ----------------------------------------------------------------------------------------- state


@struct.dataclass
class TrainState:
    """Everything that evolves in training (leading [R] axis in a sweep)."""

    step: jax.Array      # [] int32 optimiser steps done
    params: Any
    opt_state: Any


def init_params(cfg: Config, key: jax.Array) -> Any:
    if cfg.net == "dipn":
        return dipn_lib.init_dipn(key, cfg.dipn)
    return gn_lib.init_gn(key, cfg.gn)


def init_state(cfg: Config, seed: int, hp_lr: float, hp_wd: float) -> TrainState:
    """Fresh state of one variant (params from ``jax.random.key(seed)``, or ``train.init_from``)."""
    if cfg.train.init_from:
        from nets.checkpoint import CheckpointError, restore_checkpoint

        try:
            params, _ = restore_checkpoint(cfg.train.init_from, expected_config=cfg.net_config)
        except (CheckpointError, OSError) as e:
            raise TrainError(f"--train.init-from {cfg.train.init_from}: {e}") from None
    else:
        params = init_params(cfg, jax.random.key(seed))
    opt = make_optimizer(cfg.train)
    opt_state = opt.init(params)
    opt_state.hyperparams["learning_rate"] = jnp.asarray(hp_lr, jnp.float32)
    opt_state.hyperparams["weight_decay"] = jnp.asarray(hp_wd, jnp.float32)
    return TrainState(jnp.zeros((), jnp.int32), params, opt_state)


def init_stacked_state(cfg: Config, variants: list[dict]) -> TrainState:
    """[R]-stacked initial state of the variants."""
    states = [init_state(cfg, v["seed"], v["lr"], v["weight_decay"]) for v in variants]
    return jax.tree.map(lambda *xs: jnp.stack(xs), *states)


def unstack(tree: Any, r: int) -> Any:
    return jax.tree.map(lambda x: x[r], tree)


# ------------------------------------------------------------------------------------ batches


def world_from_pool(pool: list | tuple):
    """The world that renders a dataset's observations: its manifest's [[name, count], ...] pool."""
    from mjx_clutter.world import PoolConfig, make_world

    return make_world(PoolConfig.from_pairs(pool))


def push_obs(world, batch: dict) -> Obs:
    """Re-render the pre-push observations of a push batch: qpos_before [B, O, 7] -> Obs [B]."""
    from mjx_clutter import render

    q = jnp.asarray(batch["qpos_before"], jnp.float32)
    return jax.vmap(lambda qq, a, c: render.render_qpos(world, qq, a, c))(q, batch["active"], batch["colour"])


def push_targets(batch: dict) -> jax.Array:
    """World deltas [B, O, 3] (dx_m, dy_m, dyaw_rad wrapped) = pose_after - pose_before."""
    from mjx_clutter import geometry

    d = jnp.asarray(batch["pose_after"], jnp.float32) - jnp.asarray(batch["pose_before"], jnp.float32)
    return d.at[..., 2].set(geometry.wrap_angle(d[..., 2]))


def push_actions(batch: dict) -> PushAction:
    return PushAction.make(batch["push_start_xy_m"], batch["push_angle_rad"], batch["push_length_m"],
                           batch["push_z_m"])


def grasp_obs(batch: dict) -> Obs:
    """Obs [B] of a grasp batch (colour = palette[seg - 1], black table)."""
    seg = jnp.asarray(batch["seg"], jnp.int32)
    pal = jnp.concatenate([jnp.zeros(seg.shape[:1] + (1, 3), jnp.uint8),
                           jnp.asarray(batch["colour"], jnp.uint8)], 1)
    colour = jax.vmap(lambda p, s: p[s])(pal, seg)
    return Obs(colour=colour, depth=jnp.asarray(batch["depth"], jnp.float32), seg=seg)




# ----------------------------------------------------------------------------------- losses


def dipn_weighted_loss(params: Any, obs: Obs, active: jax.Array, push: PushAction, target_world: jax.Array,
                       pos_weight: jax.Array, rot_weight: jax.Array, *, config: DIPNConfig,
                       beta: float, mirror: jax.Array | None = None) -> jax.Array:
    """``dipn.dipn_loss`` with per-component weights (1, 1 gives exactly ``dipn_loss``).

    mirror [B] bool (optional): those pushes are seen mirrored about the push line, and their
    frame targets (dx, dy, dtheta) become (dx, -dy, -dtheta).
    """
    mirror = jnp.zeros(active.shape[:1], bool) if mirror is None else mirror
    inputs = jax.vmap(lambda o, a, p, m: dipn_lib.dipn_inputs(o, a, p, config=config, mirror=m))(
        obs, active, push, mirror)
    pred = dipn_lib.apply_dipn(params, inputs, config=config)
    target = jax.vmap(dipn_lib.world_to_frame_deltas)(inputs.frame, target_world)
    target = dipn_lib.mirror_frame_deltas(target, mirror[:, None])
    w = jnp.stack([pos_weight, pos_weight, rot_weight]).astype(jnp.float32)
    m = jnp.broadcast_to(inputs.active[..., None], pred.shape).astype(jnp.float32)
    per = dipn_lib.smooth_l1(pred - target, beta) * w
    return (per * m).sum() / jnp.maximum(m.sum(), 1.0)


def make_loss_fn(cfg: Config, world) -> Callable[[Any, dict, HParams], jax.Array]:
    """loss(params, prepared batch, hp) for one variant. The batch is prepared once per step
    (``prepare_batch``) and shared by all variants."""
    if cfg.net == "dipn":
        def loss(params, b, hp):
            return dipn_weighted_loss(params, b["obs"], b["active"], b["push"], b["target"], hp.pos_weight,
                                      hp.rot_weight, config=cfg.dipn, beta=cfg.loss.dipn_beta,
                                      mirror=b.get("mirror"))
    else:
        def loss(params, b, hp):
            return gn_lib.gn_loss(params, b["obs"], b["rotation"], b["pixel"], b["label"], config=cfg.gn,
                                  positive_weight=hp.gn_positive_weight, delta=cfg.loss.gn_delta,
                                  map_weight=cfg.loss.gn_map_weight, collision_weight=cfg.loss.gn_collision_weight)
    return loss


def mirror_draws(cfg: Config, step: jax.Array, batch_size: int) -> jax.Array:
    """[B] bool: which pushes of the batch at optimiser step ``step`` are mirrored (p = 1/2)."""
    key = jax.random.fold_in(jax.random.key(cfg.data.shuffle_seed), step)
    return jax.random.bernoulli(key, 0.5, (batch_size,))


def prepare_batch(cfg: Config, world, batch: dict, step: jax.Array | None = None) -> dict:
    """Raw numpy fields [B, ...] -> network inputs (renders push observations). Traced.

    With ``step`` (training) and ``cfg.data.mirror_augment``, DIPN batches carry ``mirror`` [B].
    """
    if cfg.net == "dipn":
        b = dict(obs=push_obs(world, batch), active=jnp.asarray(batch["active"], bool),
                 push=push_actions(batch), target=push_targets(batch))
        if cfg.data.mirror_augment and step is not None:
            b["mirror"] = mirror_draws(cfg, step, b["active"].shape[0])
        return b
    return dict(obs=grasp_obs(batch), rotation=jnp.asarray(batch["grasp_rotation"], jnp.int32),
                pixel=jnp.asarray(batch["grasp_pixel"], jnp.int32),
                label=jnp.asarray(batch["success"], jnp.float32))


# ------------------------------------------------------------------------------ compiled chunk


def resolve_step_loop(t: TrainConfig) -> str:
    """``t.step_loop`` with "auto" resolved for the default backend: "python" on the CPU, else "scan"."""
    if t.step_loop != "auto":
        return t.step_loop
    return "python" if jax.default_backend() == "cpu" else "scan"


def make_train_chunk(cfg: Config, world, dp: DataParallel | None = None) -> Callable:
    """chunk(state [R], hp [R], batches {field: [T, B, ...]}) -> (state, {loss, lr, grad_norm}: [T, R]).

    One optimiser step per batch along T, every variant vmapped; the state is donated. The T steps
    run as one jitted ``lax.scan`` or, with ``cfg.train.step_loop`` "python" (the CPU's "auto"), as
    T calls of one jitted step. With ``dp`` the state stays replicated on its mesh and batches
    arrive split along B (``dp.shard(b, 1)``); the gradient of the batch-mean loss is then
    all-reduced by XLA.
    """
    loss_fn = make_loss_fn(cfg, world)
    opt = make_optimizer(cfg.train)
    t = cfg.train

    def variant_step(state: TrainState, hp: HParams, b: dict):
        loss, grads = jax.value_and_grad(loss_fn)(state.params, b, hp)
        lr = hp.lr * lr_factor(state.step, t)
        opt_state = state.opt_state
        opt_state.hyperparams["learning_rate"] = lr
        opt_state.hyperparams["weight_decay"] = hp.weight_decay
        updates, opt_state = opt.update(grads, opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        return TrainState(state.step + 1, params, opt_state), dict(
            loss=loss, lr=lr, grad_norm=optax.tree.norm(grads))

    def one(st, hp, raw):
        b = prepare_batch(cfg, world, raw, st.step[0])  # rendered once, shared by the R variants
        return jax.vmap(variant_step, in_axes=(0, 0, None))(st, hp, b)

    loop = resolve_step_loop(t)
    shard = {} if dp is None else dict(in_shardings=(dp.replicated, dp.replicated, dp.batch_sharding(1)),
                                       out_shardings=(dp.replicated, dp.replicated))
    if loop == "scan":
        return jax.jit(lambda state, hp, batches: jax.lax.scan(lambda st, raw: one(st, hp, raw), state, batches),
                       donate_argnums=(0,), **shard)

    def indexed(state, hp, batches, i):  # step i of the chunk
        return one(state, hp, jax.tree.map(lambda x: jax.lax.dynamic_index_in_dim(x, i, 0, keepdims=False), batches))

    step_fn = jax.jit(indexed, donate_argnums=(0,),
                      **({} if dp is None else dict(in_shardings=shard["in_shardings"] + (None,),
                                                    out_shardings=shard["out_shardings"])))

    def chunk(state, hp, batches):
        batches = jax.tree.map(jnp.asarray, batches)  # on the device once, not per step
        rows = []
        for i in range(jax.tree.leaves(batches)[0].shape[0]):
            state, row = step_fn(state, hp, batches, np.int32(i))
            rows.append(row)
        return state, jax.tree.map(lambda *x: jnp.stack(x), *rows)

    return chunk


def make_eval_fn(cfg: Config, world) -> Callable:
    """jit(eval(params [R], raw batch [B]) -> per-sample outputs) used by :func:`evaluate`.

    DIPN: (pred [R, B, O, 3] world deltas, target [B, O, 3], active [B, O] (active and visible)).
    GN: (score [R, B] of the executed grasp (``gn.executed_grasp_value``), label [B]).
    """
    if cfg.net == "dipn":
        def f(params, raw):
            b = prepare_batch(cfg, world, raw)

            def one(p):
                return jax.vmap(lambda o, a, pu: dipn_lib.predict_world_deltas(p, o, a, pu, config=cfg.dipn))(
                    b["obs"], b["active"], b["push"])

            vis = jax.vmap(lambda o, a, pu: dipn_lib.dipn_inputs(o, a, pu, config=cfg.dipn).active)(
                b["obs"], b["active"], b["push"])
            return jax.vmap(one)(params), b["target"], vis
    else:
        def f(params, raw):
            b = prepare_batch(cfg, world, raw)

            def one(p):
                return jax.vmap(lambda o, k, px: gn_lib.executed_grasp_value(p, o, k, px, config=cfg.gn))(
                    b["obs"], b["rotation"], b["pixel"])

            return jax.vmap(one)(params), b["label"]
    return jax.jit(f)


def _pad_batch(batch: dict, size: int) -> tuple[dict, int]:
    n = len(next(iter(batch.values())))
    if n == size:
        return batch, n
    return {k: np.concatenate([v, np.repeat(v[-1:], size - n, 0)]) for k, v in batch.items()}, n


def eval_outputs(cfg: Config, eval_fn: Callable, params: Any, eval_data: dict) -> tuple[np.ndarray, ...]:
    """``eval_fn`` over ``eval_data`` in padded chunks of ``cfg.train.eval_batch``, concatenated:
    DIPN (pred [R, N, O, 3], target [N, O, 3], active [N, O]); GN (score [R, N], label [N])."""
    n = len(next(iter(eval_data.values())))
    bs = cfg.train.eval_batch
    outs = []
    for i in range(0, n, bs):
        chunk = {k: v[i:i + bs] for k, v in eval_data.items()}
        chunk, m = _pad_batch(chunk, bs)
        res = jax.device_get(eval_fn(params, chunk))
        outs.append(tuple((x[:, :m] if j == 0 else x[:m]) for j, x in enumerate(res)))
    return tuple(np.concatenate([o[j] for o in outs], 1 if j == 0 else 0) for j in range(len(outs[0])))


def evaluate(cfg: Config, eval_fn: Callable, params: Any, eval_data: dict, num_variants: int,
             train_positive_rate: float | None = None, *, outputs: tuple | None = None) -> list[dict]:
    """Held-out metrics per variant, each next to its baseline (``outputs``: those of
    :func:`eval_outputs` for these arguments, when the caller has them already).

    DIPN: ``metrics.dipn_metrics`` (pos_err_mm, rot_err_deg, within_*; ``baseline_*`` = nothing
    moves) and ``abs_err_m_or_rad``, the mean absolute world-frame error over active slots
    (x, y in metres and yaw in radians pooled, beside the nothing-moves value).
    GN: ``metrics.gn_metrics`` (accuracy, precision,
    recall, auc) plus ``baseline_accuracy`` (always predicting the training majority class),
    ``baseline_auc`` 0.5 and the Huber loss at the executed rotation vs a constant prediction of
    the training success rate (``baseline_loss``).
    """
    outs = eval_outputs(cfg, eval_fn, params, eval_data) if outputs is None else outputs
    rows = []
    if cfg.net == "dipn":
        pred, target, active = outs
        for r in range(num_variants):
            m = {k: float(v) for k, v in metrics_lib.dipn_metrics(pred[r], target, active).items()}
            mask = np.broadcast_to(active[..., None], target.shape)
            err = np.abs(pred[r] - target)
            m["abs_err_m_or_rad"] = float((err * mask).sum() / max(mask.sum(), 1))
            m["baseline_abs_err_m_or_rad"] = float((np.abs(target) * mask).sum() / max(mask.sum(), 1))
            rows.append(m)
    else:
        score, label = outs
        rate = float(label.mean()) if train_positive_rate is None else train_positive_rate
        for r in range(num_variants):
            m = {k: float(v) for k, v in metrics_lib.gn_metrics(score[r], label > 0.5).items()}
            m["baseline_accuracy"] = float(np.mean((label > 0.5) == (rate > 0.5)))
            m["baseline_auc"] = 0.5
            m["loss"] = float(np.mean(np.asarray(gn_lib.huber(jnp.asarray(score[r] - label), cfg.loss.gn_delta))))
            m["baseline_loss"] = float(np.mean(np.asarray(gn_lib.huber(jnp.asarray(rate - label), cfg.loss.gn_delta))))
            rows.append(m)
    return rows


def selection_metric(cfg: Config, rows: list[dict]) -> float:
    """Lower is better: DIPN mean position error (mm), GN 1 - AUC (mean over variants)."""
    if cfg.net == "dipn":
        return float(np.mean([r["pos_err_mm"] for r in rows]))
    vals = [1.0 - r["auc"] for r in rows if np.isfinite(r["auc"])]
    return float(np.mean(vals)) if vals else float(np.mean([r["loss"] for r in rows]))


# --------------------------------------------------------------------------------- checkpoints


def _checkpointer():
    """An orbax checkpointer local to this process: checkpoints hold host copies of the
    replicated state, written by process 0 and read by every process, so no cross-process barrier."""
    import orbax.checkpoint as ocp

    me = jax.process_index()
    return ocp.StandardCheckpointer(multiprocessing_options=ocp.options.MultiprocessingOptions(
        primary_host=me, active_processes={me}))


def save_train_checkpoint(path: Path, state: TrainState, meta: dict) -> None:
    """Write ``state`` (orbax) and ``meta.json`` (written last = complete) to ``path`` atomically
    (into ``path.tmp``, then swapped in)."""

    path = Path(path).absolute()
    tmp = path.with_name(path.name + ".tmp")
    old = path.with_name(path.name + ".old")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    ck = _checkpointer()
    ck.save(tmp / "state", host_copy(state))
    ck.wait_until_finished()
    (tmp / "meta.json").write_text(json.dumps(meta, indent=1, sort_keys=True))
    shutil.rmtree(old, ignore_errors=True)
    if path.exists():
        os.replace(path, old)
    os.replace(tmp, path)
    shutil.rmtree(old, ignore_errors=True)


def load_train_checkpoint(path: Path, abstract_state: TrainState) -> tuple[TrainState, dict]:
    """Restore (state, meta); a missing or corrupt checkpoint is a TrainError naming the file."""

    path = Path(path).absolute()
    if not path.exists() and path.with_name(path.name + ".old").exists():
        path = path.with_name(path.name + ".old")  # interrupted between the two renames
    mfile = path / "meta.json"
    if not mfile.exists():
        raise TrainError(f"checkpoint {path}: meta.json is missing (incomplete or not a training checkpoint)")
    try:
        meta = json.loads(mfile.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise TrainError(f"checkpoint {mfile}: corrupt JSON ({e})") from None
    if meta.get("format") != RUN_FORMAT or meta.get("version") != RUN_VERSION:
        raise TrainError(f"checkpoint {mfile}: not a {RUN_FORMAT} v{RUN_VERSION} checkpoint")
    target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), abstract_state)
    try:
        state = _checkpointer().restore(path / "state", target)
    except Exception as e:  # orbax raises many types
        msg = str(e).splitlines()[0][:300] if str(e) else ""
        raise TrainError(f"checkpoint {path / 'state'} cannot be restored into this run's state "
                         f"({type(e).__name__}: {msg}); is it from another config?") from None
    return state, meta


def config_to_json(cfg: Config) -> dict:
    return dataclasses.asdict(cfg)


# fields whose default changed after configs were saved without them: such a config had these
LEGACY_DEFAULTS = {"data": {"split_by": "index"}}


def _field_defaults() -> dict:
    """{section: {field: default}} of the config classes (a saved config lacking a field had it
    at its default, or at its ``LEGACY_DEFAULTS`` value)."""
    out = {k: v for k, v in dataclasses.asdict(Config()).items() if isinstance(v, dict)}
    for section, fields in LEGACY_DEFAULTS.items():
        out[section] = {**out[section], **fields}
    return out


def _jsonable(x):
    return json.loads(json.dumps(x))


# ---------------------------------------------------------------------------------------- logs


class Logger:
    """JSONL rows (``metrics.jsonl``), optional TensorBoard scalars, optional tqdm bar."""

    def __init__(self, run_dir: Path, total: int, initial: int, progress: bool, tensorboard: bool,
                 truncate_after: int | None):
        self.path = run_dir / "metrics.jsonl"
        if truncate_after is not None and self.path.exists():
            # drop rows an interrupted run wrote after its last checkpoint
            keep = [ln for ln in self.path.read_text().splitlines()
                    if ln.strip() and json.loads(ln).get("step", 0) <= truncate_after]
            self.path.write_text("".join(ln + "\n" for ln in keep))
        elif truncate_after is None and self.path.exists():
            self.path.unlink()
        self.f = open(self.path, "a")
        self.tb = None
        if tensorboard:
            try:
                from tensorboardX import SummaryWriter

                self.tb = SummaryWriter(str(run_dir / "tb"), purge_step=initial if initial else None)
            except ImportError:
                self.tb = None
        self.bar = None
        if progress:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True)

    def write(self, step: int, split: str, variant: int, values: dict) -> None:
        row = dict(step=step, split=split, variant=variant, time=time.time(),
                   **{k: (None if not np.isfinite(v) else float(v)) for k, v in values.items()})
        self.f.write(json.dumps(row) + "\n")
        if self.tb is not None:
            for k, v in values.items():
                if np.isfinite(v):
                    self.tb.add_scalar(f"{split}/{k}/v{variant}", float(v), step)

    def flush(self) -> None:
        self.f.flush()
        if self.tb is not None:
            self.tb.flush()

    def progress(self, n: int, text: str) -> None:
        if self.bar is not None:
            self.bar.update(n)
            self.bar.set_postfix_str(text)

    def close(self) -> None:
        self.f.close()
        if self.tb is not None:
            self.tb.close()
        if self.bar is not None:
            self.bar.close()


class _NullLogger:
    """What processes other than 0 log: nothing."""

    def write(self, *a) -> None: ...
    def flush(self) -> None: ...
    def progress(self, *a) -> None: ...
    def close(self) -> None: ...


# ------------------------------------------------------------------------------------ the loop


@dataclasses.dataclass
class RunResult:
    """What ``train`` returns: the final stacked state, the last evaluation rows per variant,
    the training-loss history [chunks, chunk_steps, R], timings (s) and the run folder."""

    state: TrainState
    variants: list[dict]
    eval_rows: list[dict]
    losses: np.ndarray
    best_metric: float
    step: int
    run_dir: Path
    compile_s: float
    train_s: float
    samples_per_s: float


def _has_checkpoint(run_dir: Path) -> bool:
    """A ``latest`` checkpoint exists (or its ``.old`` copy, if interrupted between the renames)."""
    latest = run_dir / "checkpoints" / "latest"
    return latest.exists() or latest.with_name("latest.old").exists()


def _prepare_run_dir(cfg: Config) -> tuple[Path, bool]:
    """Create the run folder / check it against a resumed one. Returns (dir, resuming)."""
    run_dir = cfg.run_dir
    cfile = run_dir / "config.json"
    has_ckpt = _has_checkpoint(run_dir)
    new = {"format": RUN_FORMAT, "version": RUN_VERSION, "config": _jsonable(config_to_json(cfg))}
    if has_ckpt:
        if not cfg.resume:
            raise TrainError(f"{run_dir} already holds a run; pass --resume to continue it or choose "
                             f"another --name")
        if not cfile.exists():
            raise TrainError(f"{cfile} is missing: cannot check that the checkpoint belongs to this config")
        try:
            old = json.loads(cfile.read_text())
        except json.JSONDecodeError as e:
            raise TrainError(f"{cfile}: corrupt JSON ({e})") from None
        # the section of the net this run does not train (gn for a DIPN run) plays no part
        unused = {"dipn": "gn", "gn": "dipn"}.get(new["config"].get("net"))
        changed = resume_differences(old.get("config", {}), new["config"], _field_defaults(),
                                     free=_RESUME_FREE + (unused,))
        if changed:
            details = [f"{k}: {x} -> {y}" for k, x, y in changed]
            raise TrainError(f"{run_dir}: cannot resume with a different config ({'; '.join(details)}); "
                             f"use another --name")
        return run_dir, True
    run_dir.mkdir(parents=True, exist_ok=True)
    tmp = cfile.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(new, indent=1, sort_keys=True))
    os.replace(tmp, cfile)
    return run_dir, False


def train(cfg: Config, *, stop_at_step: int | None = None, generator_factory: Callable | None = None,
          log_fn: Callable[[str], None] | None = print) -> RunResult:
    """Train (or resume) the run ``cfg`` describes; returns a :class:`RunResult`.

    stop_at_step: stop after the chunk that reaches this step (after its checkpoint), as an
        interruption would; a later call with the same config resumes from the checkpoint.
    generator_factory: (kind, gen config) -> generator, for tests of the on-the-fly path.
    """
    say = log_fn or (lambda s: None)
    validate(cfg)
    try:
        initialize(cfg.parallel)
        dp = make_data_parallel(cfg.parallel, cfg.train.batch_size)
    except ParallelError as e:
        raise TrainError(str(e)) from None
    main = dp.is_main  # only process 0 writes
    if not main:
        say = lambda s: None  # noqa: E731
    variants = sweep_variants(cfg)
    r = len(variants)
    hp = dp.replicate(stacked_hparams(variants))
    t = cfg.train
    source = make_source(cfg, generator_factory)  # data errors before anything is written
    warning = init_split_warning(cfg)
    if warning:
        say(warning)
    if main:
        run_dir, resuming = _prepare_run_dir(cfg)
    else:
        run_dir = cfg.run_dir
        resuming = _has_checkpoint(run_dir)
    world = world_from_pool(source.pool) if cfg.net == "dipn" else None

    state = init_stacked_state(cfg, variants)
    ck_dir = run_dir / "checkpoints"
    start, best = 0, math.inf
    if resuming:
        state, meta = load_train_checkpoint(ck_dir / "latest", state)
        start, best = int(meta["step"]), float(meta.get("best_metric", math.inf))
        source.restore_position(meta["data"])
        say(f"resuming {run_dir} at step {start}")
    state = dp.replicate(state)
    if dp.num_devices > 1:
        say(f"data parallel: batch {t.batch_size} split over {dp.num_devices} devices "
            f"({dp.process_count} process(es))")
    chunk_fn = make_train_chunk(cfg, world, dp)
    eval_fn = make_eval_fn(cfg, world)
    eval_data = source.eval_data()
    log = (Logger(run_dir, t.steps, start, cfg.progress, cfg.tensorboard, start if resuming else None)
           if main else _NullLogger())
    end = t.steps if stop_at_step is None else min(t.steps, max(stop_at_step, start))
    pre = Prefetcher(source, start, t.chunk_steps, end, cfg.data.prefetch_chunks)
    losses, rows = [], []
    compile_s = train_s = 0.0
    timed_samples = 0
    step = start
    try:
        while step < end:
            s0, batches, position = pre.get()
            assert s0 == step
            tic = time.perf_counter()
            state, out = chunk_fn(state, hp, dp.shard(batches, 1))
            out = jax.device_get(out)
            dt = time.perf_counter() - tic
            if compile_s == 0.0:
                compile_s = dt
            else:
                train_s += dt
                timed_samples += t.chunk_steps * t.batch_size * r
            step += t.chunk_steps
            losses.append(out["loss"])
            for v in range(r):
                log.write(step, "train", v, {"loss": float(out["loss"][:, v].mean()),
                                             "lr": float(out["lr"][-1, v]),
                                             "grad_norm": float(out["grad_norm"][:, v].mean())})
            if not np.all(np.isfinite(out["loss"])):
                bad = sorted({int(v) for v in np.nonzero(~np.isfinite(out["loss"]))[1]})
                say(f"warning: non-finite training loss at step {step} in variant(s) {bad}")
            text = f"loss {float(out['loss'][-1].mean()):.4g}"
            if step % t.eval_every == 0 or step == t.steps:
                rows = evaluate(cfg, eval_fn, local_copy(state.params), eval_data, r, source.train_positive_rate(step))
                for v, m in enumerate(rows):
                    log.write(step, "eval", v, m)
                metric = selection_metric(cfg, rows)
                text += f" eval {metric:.4g}"
                if metric < best:
                    best = metric
                    if main:
                        save_train_checkpoint(ck_dir / "best", state,
                                              dict(_meta(cfg, step, best, source, variants), eval=_jsonable(rows)))
            if main and (step % t.checkpoint_every == 0 or step == end):
                save_train_checkpoint(ck_dir / "latest", state, _meta(cfg, step, best, source, variants,
                                                                      position))
            log.flush()
            log.progress(t.chunk_steps, text)
    finally:
        pre.close()
        log.close()
    if main and step >= t.steps and cfg.export:
        export_params(cfg, host_copy(state.params), run_dir / "export", variants,
                      dict(step=step, eval=rows, best_metric=best, data=data_metadata(cfg.data)))
    sps = timed_samples / train_s if train_s > 0 else float("nan")
    return RunResult(state, variants, rows, np.asarray(losses), best, step, run_dir, compile_s, train_s, sps)


def _meta(cfg: Config, step: int, best: float, source, variants, position: dict | None = None) -> dict:
    return dict(format=RUN_FORMAT, version=RUN_VERSION, step=step, best_metric=best,
                data=position if position is not None else source.position(step), variants=variants,
                net=cfg.net)


def init_split_warning(cfg: Config) -> str | None:
    """A warning when ``--train.init-from`` names an export trained with another held-out split
    than this run's: the held-out scores would then count scenes the starting net trained on."""
    if not cfg.train.init_from or cfg.data.on_the_fly or cfg.data.eval_folder is not None:
        return None
    from nets.checkpoint import CheckpointError

    try:
        was = export_split_by(cfg.train.init_from)
    except CheckpointError:
        return None  # restoring it says what is wrong
    if was == cfg.data.split_by:
        return None
    return (f"warning: --train.init-from {cfg.train.init_from} was trained with its folders split by {was}; this "
            f"run splits by {cfg.data.split_by}, so its held-out pushes or grasps include samples the starting "
            f"net trained on (pass --data.split-by {was} to keep them out)")


def export_split_by(path: str | os.PathLike) -> str:
    """How the run that exported the checkpoint at ``path`` split its folders
    (``metadata["data"]["split_by"]``, :func:`data_metadata`); "index" for an export that does not
    say (every export made before the scene split existed)."""
    from nets.checkpoint import read_checkpoint_info

    data = read_checkpoint_info(path).get("metadata", {}).get("data") or {}
    return str(data.get("split_by", LEGACY_DEFAULTS["data"]["split_by"]))


def data_metadata(data: DataConfig) -> dict:
    """What an export was trained and scored on (``metadata["data"]``): its folders and how they
    were split, so ``nets.score`` holds out the same samples (``split_by``)."""
    return dict(folders=[f for f in (data.folder, *data.extra_folders) if f], on_the_fly=data.on_the_fly,
                eval_folder=data.eval_folder, split_by=data.split_by, holdout_fraction=data.holdout_fraction,
                split_seed=data.split_seed)


def export_params(cfg: Config, params: Any, out: Path, variants: list[dict], metadata: dict) -> list[Path]:
    """One ``nets.checkpoint`` per variant (``out/v<r>``), loadable with ``restore_checkpoint``."""
    from nets import checkpoint

    paths = []
    for v, var in enumerate(variants):
        p = checkpoint.save_checkpoint(out / f"v{v}", unstack(params, v), cfg.net_config,
                                       metadata=_jsonable(dict(metadata, variant=var, eval=(
                                           metadata.get("eval") or [{}] * len(variants))[v])),
                                       overwrite=True)
        paths.append(p)
    return paths


def load_run_params(run_dir: str | os.PathLike, which: Literal["latest", "best"] = "latest") -> tuple[Any, Config]:
    """Stacked params [R, ...] and the Config of a run folder's checkpoint."""
    run_dir = Path(run_dir)
    cfile = run_dir / "config.json"
    if not cfile.exists():
        raise TrainError(f"{run_dir}: no config.json (not a training run folder)")
    cfg = config_from_json(json.loads(cfile.read_text())["config"])
    variants = sweep_variants(cfg)
    state, _ = load_train_checkpoint(run_dir / "checkpoints" / which, init_abstract_state(cfg, variants))
    return state.params, cfg


def export_run(run_dir: str | os.PathLike, out: str | os.PathLike, which: Literal["latest", "best"] = "best",
               variant: int = 0) -> Path:
    """Write one variant of a run's checkpoint as a ``nets.checkpoint`` (for a run stopped before
    its own export, e.g. by a time limit). Returns the checkpoint folder."""
    from nets import checkpoint

    if not (Path(run_dir) / "checkpoints" / which).exists():
        raise TrainError(f"{run_dir}: no {which!r} checkpoint yet (the run stopped before its first "
                         f"checkpoint; see --train.checkpoint-every)")
    params, cfg = load_run_params(run_dir, which)
    meta = json.loads((Path(run_dir) / "checkpoints" / which / "meta.json").read_text())
    return checkpoint.save_checkpoint(Path(out), unstack(params, variant), cfg.net_config, overwrite=True,
                                      metadata=_jsonable(dict(step=meta["step"], best_metric=meta.get("best_metric"),
                                                              data=data_metadata(cfg.data),
                                                              variant=meta["variants"][variant], source=str(run_dir),
                                                              checkpoint=which, **({"eval": meta["eval"][variant]}
                                                                                   if "eval" in meta else {}))))


def init_abstract_state(cfg: Config, variants: list[dict]) -> TrainState:
    return jax.eval_shape(lambda: init_stacked_state(cfg, variants))


def config_from_json(d: dict) -> Config:
    """Inverse of :func:`config_to_json` (lists back to tuples)."""
    from nets.checkpoint import _to_tuple

    d = {**d, **{sec: {**fields, **d[sec]} for sec, fields in LEGACY_DEFAULTS.items() if isinstance(d.get(sec), dict)}}

    def build(cls, dd):
        kw = {}
        for f in dataclasses.fields(cls):
            if f.name not in dd:
                continue
            v = dd[f.name]
            sub = {"dipn": DIPNConfig, "gn": GNConfig, "data": DataConfig, "train": TrainConfig,
                   "loss": LossConfig, "sweep": SweepConfig,
                   "parallel": ParallelConfig}.get(f.name) if cls is Config else None
            kw[f.name] = build(sub, v) if sub else _to_tuple(v)
        return cls(**kw)

    return build(Config, d)
