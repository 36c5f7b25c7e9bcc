"""The typed configs of a training run (``train.py`` exposes every field through tyro).

``Config`` holds one run: which net, its architecture (``nets.dipn.DIPNConfig`` /
``nets.gn.GNConfig``), the data (:class:`DataConfig`), the optimisation (:class:`TrainConfig`),
the loss (:class:`LossConfig`), the variants trained together (:class:`SweepConfig`) and the
device layout (``nets.parallel.ParallelConfig``). ``nets.training.validate`` checks one.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

from mjx_clutter.dataset import SplitBy
from nets.dipn import DIPNConfig
from nets.gn import GNConfig
from nets.parallel import ParallelConfig


class TrainError(RuntimeError):
    """A run that cannot start or resume (bad data, checkpoint or config); the message says why."""


# ----------------------------------------------------------------------------------------- configs


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Where samples come from.

    folder: a datagen dataset folder (push data for DIPN, grasp data for GN).
    extra_folders: more folders of the same kind and pool, read together with ``folder``
        (``dataset.ConcatDataset``); each is split into train / held out as it would be alone.
    on_the_fly: generate samples in this process with the datagen generator instead (``gen_*``
        fields; ``engine`` cpu = MuJoCo C, mjx = batched MJX). The held-out set is then
        ``eval_samples`` samples generated once from generator batches ``EVAL_BATCH_OFFSET + b``
        (keys the train stream never reaches).
    holdout_fraction: share of a folder held out for evaluation (a fixed split, ``split_seed``);
        ``eval_folder`` uses another dataset instead. At most ``eval_samples`` are evaluated.
    split_by: "scene" (the default): whole scenes held out, chosen by a key of what the scene maker
        drew (``dataset.scene_keys``), so every push or grasp of one settled scene lands on one side
        and a folder remade from the same seed with other physics holds out the same scenes.
        "index": a seeded permutation of the sample indices (every run before this field existed;
        a saved config without it resumes and exports as "index").
    shuffle_seed: minibatch order (shared by all variants of a sweep).
    mirror_augment: DIPN only: each training push is seen mirrored about its push line with
        probability 1/2 (``dipn.dipn_inputs(mirror=True)``; targets' lateral shift and turn negated),
        drawn from ``shuffle_seed`` and the step, so a resumed run draws the same. Friction is
        isotropic, so the mirrored push is the physics of the mirrored scene.
    """

    folder: str | None = None  # datagen dataset folder (push data for DIPN, grasp data for GN)
    extra_folders: tuple[str, ...] = ()  # more folders of the same kind and pool, read with --data.folder
    on_the_fly: bool = False  # generate samples in this process (--data.gen-*) instead of a folder
    eval_folder: str | None = None  # folder data: held-out set from this folder; None = split --data.folder
    holdout_fraction: float = 0.1  # held-out share of each folder, in [0, 1) (unused with --data.eval-folder)
    split_seed: int = 0  # seed of the fixed train / held-out split of a folder
    split_by: SplitBy = "scene"  # hold out whole scenes (by scene key) or sample indices
    shuffle_seed: int = 0  # seed of the folder minibatch order and the mirror draws (all variants)
    mirror_augment: bool = False  # DIPN: see each training push mirrored about its push line, p = 1/2
    eval_samples: int = 256  # held-out samples evaluated (folder: at most this many; on the fly: made once)
    verify_checksums: bool = False  # check every shard's checksum when a folder is opened (slower start)
    prefetch_chunks: int = 2  # chunks of batches a background thread prepares ahead (< 1 acts as 1)
    engine: Literal["cpu", "mjx"] = "cpu"  # on-the-fly simulator: cpu = MuJoCo C, mjx = batched MJX
    gen_pool: str = "tiny"  # on-the-fly object pool (a name in mjx_clutter.world.POOLS)
    gen_batch: int = 16  # on-the-fly scenes simulated per generator call (multiple of the local devices)
    gen_seed: int = 0  # on-the-fly generator seed (training stream and held-out set)
    gen_packed_max_objects: int = 4  # DIPN on the fly: most objects in a packed scene (fewest: min(3, this))
    gen_max_objects: int = 4  # GN on the fly: scenes are random drops of 1 to this many objects


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation. Step counts are optimiser steps; eval/checkpoint periods are multiples of
    ``chunk_steps`` (the steps one compiled call runs).

    optimizer: "sgd" (momentum, L2 weight decay added to the gradient as torch SGD), "adam" (L2 as
        torch Adam) or "adamw" (decoupled). schedule: linear warm-up from ``warmup_factor * lr``
        over ``warmup_steps``, then "cosine" (to ``min_lr_factor * lr`` at ``steps``), "step"
        (x ``step_factor`` every ``step_every`` steps) or "constant".
    lr / weight_decay are the defaults of the traced hyper-parameters (``--sweep.*`` overrides).
    """

    steps: int = 200  # optimiser steps of the run (a multiple of --train.chunk-steps)
    batch_size: int = 8  # samples per optimiser step (global: split over data-parallel devices)
    chunk_steps: int = 10  # optimiser steps per compiled call (lax.scan); train-loss rows average these
    # how a chunk's steps run: "scan" (one compiled lax.scan), "python" (a compiled step called per
    # step), "auto" = python on the CPU, where XLA runs these conv nets about 5x slower inside a
    # scan (docs/benchmarks.md, "Training steps on the CPU"), scan elsewhere
    step_loop: Literal["auto", "scan", "python"] = "auto"
    optimizer: Literal["sgd", "adam", "adamw"] = "sgd"  # sgd/adam: L2 on the gradient; adamw: decoupled decay
    lr: float = 1e-3  # peak learning rate (after warm-up); --sweep.lr trains several
    momentum: float = 0.9  # SGD momentum (sgd only)
    weight_decay: float = 1e-4  # weight decay (see --train.optimizer); --sweep.weight-decay trains several
    grad_clip_norm: float = 0.0  # clip gradients to this global L2 norm; 0 = off
    schedule: Literal["cosine", "step", "constant"] = "cosine"  # lr schedule after the warm-up
    warmup_steps: int = 0  # steps of linear lr warm-up; 0 = none
    warmup_factor: float = 1e-3  # lr at the warm-up's first step, as a fraction of --train.lr
    min_lr_factor: float = 0.0  # cosine: lr at --train.steps, as a fraction of --train.lr
    step_every: int = 2000  # step schedule: steps between lr drops (counted from step 0)
    step_factor: float = 0.5  # step schedule: lr multiplier at each drop
    seed: int = 0  # parameter init seed (unused with --train.init-from); --sweep.seeds trains several
    init_from: str = ""  # a nets.checkpoint folder of the same net config to start from ("" = random init)
    eval_every: int = 50  # steps between held-out evaluations (multiple of chunk-steps; also at the end)
    eval_batch: int = 16  # held-out samples per compiled evaluation call (the last call is padded)
    checkpoint_every: int = 50  # steps between checkpoints (a multiple of chunk-steps; also at the end)


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Loss settings. DIPN: SmoothL1(beta) on push-frame (dx_px, dy_px, dtheta_deg), position
    terms x ``pos_weight``, rotation x ``rot_weight`` (1, 1 = ``dipn_loss``). GN: ``gn_loss`` with
    ``positive_weight`` on successful grasps and Huber ``delta``. ``pos_weight``, ``rot_weight``
    and ``gn_positive_weight`` are traced (``--sweep.*`` trains several at once); the fields
    marked static are compiled in (one value per run)."""

    dipn_beta: float = 2.0  # static: DIPN SmoothL1 beta, in the targets' units (px, px, deg)
    pos_weight: float = 1.0  # DIPN: weight of the dx_px and dy_px loss terms
    rot_weight: float = 1.0  # DIPN: weight of the dtheta_deg loss term
    gn_positive_weight: float = 2.0  # GN: loss weight of a successful grasp (a failed one weighs 1)
    gn_delta: float = 1.0  # static: GN Huber delta (SmoothL1 beta), also of the held-out loss
    gn_map_weight: float = 0.0  # static: x the heuristic-map loss (gn.foreground_labels); 0 = off
    # static: x the originals' collision negatives (gn.collision_negatives_loss); 0 = off
    gn_collision_weight: float = 0.0


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """Variants trained together in one compiled program. Empty = the base value. The variants
    are the Cartesian product of the non-empty lists (``zip``: element-wise, lists of equal
    length or length 1)."""

    seeds: tuple[int, ...] = ()  # parameter init seeds (--train.seed values)
    lr: tuple[float, ...] = ()  # peak learning rates (--train.lr values)
    weight_decay: tuple[float, ...] = ()  # weight decays (--train.weight-decay values)
    pos_weight: tuple[float, ...] = ()  # DIPN position loss weights (--loss.pos-weight values)
    rot_weight: tuple[float, ...] = ()  # DIPN rotation loss weights (--loss.rot-weight values)
    gn_positive_weight: tuple[float, ...] = ()  # GN success weights (--loss.gn-positive-weight values)
    zip: bool = False  # pair the lists element-wise instead of taking their Cartesian product


@dataclasses.dataclass(frozen=True)
class Config:
    """One training run. ``net`` picks which of ``dipn`` / ``gn`` is trained."""

    net: Literal["dipn", "gn"] = "dipn"  # the network trained (the other net's options are unused)
    name: str = "run"  # run name: outputs go to <out-dir>/<name>/
    out_dir: str = "runs"  # folder that holds the run folders
    dipn: DIPNConfig = DIPNConfig()
    gn: GNConfig = GNConfig()
    data: DataConfig = DataConfig()
    train: TrainConfig = TrainConfig()
    loss: LossConfig = LossConfig()
    sweep: SweepConfig = SweepConfig()
    parallel: ParallelConfig = ParallelConfig()
    resume: bool = True  # continue from <out-dir>/<name>/checkpoints/latest if it exists (off: refuse)
    progress: bool = True  # show a tqdm progress bar
    tensorboard: bool = True  # write TensorBoard scalars to <run>/tb/ (skipped without tensorboardX)
    export: bool = True  # write nets.checkpoint files of the final params per variant (<run>/export/v<r>)

    @property
    def run_dir(self) -> Path:
        return Path(self.out_dir) / self.name

    @property
    def net_config(self) -> DIPNConfig | GNConfig:
        return self.dipn if self.net == "dipn" else self.gn
