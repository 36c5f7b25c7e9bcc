"""Where training batches come from: a datagen folder, or the datagen generator in this process.

:class:`FolderSource` reads minibatch ``s`` of a folder as a pure function of (shuffle seed, s),
so a resumed run sees the same batches; :class:`OnTheFlySource` generates samples and keeps its
(generator batch, position) frontier for the checkpoint. Both hand out ``chunk(step, n)``: a dict
of ``[n, batch, ...]`` arrays of :func:`needed_fields`. :class:`Prefetcher` runs ``chunk`` ahead
on a background thread.
"""

from __future__ import annotations

import bisect
import os
import queue
import threading
from collections.abc import Callable

import numpy as np

from nets.train_config import Config, TrainError

PUSH_FIELDS = ("qpos_before", "pose_before", "pose_after", "active", "colour", "push_start_xy_m",
               "push_angle_rad", "push_length_m", "push_z_m")
GRASP_FIELDS = ("depth", "seg", "colour", "grasp_pixel", "grasp_rotation", "success")


def needed_fields(net: str) -> tuple[str, ...]:
    return PUSH_FIELDS if net == "dipn" else GRASP_FIELDS

class FolderSource:
    """Minibatches of a datagen folder. Batch ``s`` is a pure function of (seed, s): exact resume."""

    def __init__(self, cfg: Config):
        from mjx_clutter import dataset as ds

        d = cfg.data
        self.ds = open_dataset(d.folder, cfg.net, d.verify_checksums)
        if d.extra_folders:
            parts = [self.ds] + [open_dataset(f, cfg.net, d.verify_checksums) for f in d.extra_folders]
            try:
                self.ds = ds.ConcatDataset(parts)
            except ds.DatasetError as e:
                raise TrainError(str(e)) from None
        self.fields = needed_fields(cfg.net)
        self.pool = self.ds.manifest["pool"]
        if d.eval_folder is not None:
            self.train_idx = np.arange(len(self.ds))
            self.eval_ds = open_dataset(d.eval_folder, cfg.net, d.verify_checksums)
            eval_idx = np.arange(len(self.eval_ds))
        else:
            try:
                self.train_idx, eval_idx = self.ds.split(d.holdout_fraction, d.split_seed, d.split_by)
            except ds.DatasetError as e:
                raise TrainError(f"{d.folder}: {e} (pass --data.split-by index)") from None
            self.eval_ds = self.ds
        self.eval_idx = eval_idx[: d.eval_samples]
        self.batch_size = cfg.train.batch_size
        self.seed = d.shuffle_seed
        if len(self.train_idx) < self.batch_size:
            raise TrainError(f"{d.folder}: {len(self.train_idx)} training samples, fewer than one batch "
                             f"of {self.batch_size} (lower --train.batch-size or --data.holdout-fraction)")
        if len(self.eval_idx) == 0:
            raise TrainError(f"{d.eval_folder or d.folder}: no held-out samples (raise "
                             f"--data.holdout-fraction or pass --data.eval-folder)")
        self.per_epoch = len(self.train_idx) // self.batch_size
        self._perm_cache: dict[int, np.ndarray] = {}
        del ds

    def _perm(self, epoch: int) -> np.ndarray:
        if epoch not in self._perm_cache:
            self._perm_cache = {epoch: np.random.default_rng([self.seed, epoch]).permutation(self.train_idx)}
        return self._perm_cache[epoch]

    def batch_indices(self, step: int) -> np.ndarray:
        epoch, i = divmod(step, self.per_epoch)
        return self._perm(epoch)[i * self.batch_size:(i + 1) * self.batch_size]

    def chunk(self, step: int, num_steps: int) -> dict:
        idx = np.concatenate([self.batch_indices(step + s) for s in range(num_steps)])
        g = self.ds.gather(idx, self.fields)
        return {k: g[k].reshape((num_steps, self.batch_size) + g[k].shape[1:]) for k in self.fields}

    def eval_data(self) -> dict:
        g = self.eval_ds.gather(self.eval_idx, self.fields)
        return {k: g[k] for k in self.fields}

    def train_positive_rate(self, step: int | None = None) -> float | None:
        if "success" not in self.ds.fields:
            return None
        success = np.concatenate([np.asarray(sh["success"]) for sh in self.ds.shards])
        return float(np.mean(success[self.train_idx]))

    def position(self, step: int) -> dict:
        return {"step": step}

    def restore_position(self, pos: dict) -> None:
        pass


def gen_config(cfg: Config, seed: int):
    """The datagen config of the on-the-fly stream."""
    from mjx_clutter import datagen

    d = cfg.data
    common = dict(out="", num_samples=0, seed=seed, pool=d.gen_pool, batch=d.gen_batch, engine=d.engine,
                  progress=False)
    if cfg.net == "dipn":
        return datagen.PushGenConfig(shard_size=d.gen_batch, packed_max_objects=d.gen_packed_max_objects,
                                     packed_min_objects=min(3, d.gen_packed_max_objects), **common)
    return datagen.GraspGenConfig(shard_size=d.gen_batch, max_objects=d.gen_max_objects, **common)


EVAL_BATCH_OFFSET = 1 << 30  # generator batch index of the on-the-fly held-out set


class OnTheFlySource:
    """Samples made by the datagen generator in this process, in (batch, position) order.

    The frontier (next generator batch, kept samples to skip in it) is stored in checkpoints.
    """

    def __init__(self, cfg: Config, generator_factory: Callable | None = None):
        from mjx_clutter import datagen
        from mjx_clutter.world import POOLS

        d = cfg.data
        if d.gen_pool not in POOLS:
            raise TrainError(f"--data.gen-pool {d.gen_pool!r}: unknown pool; known: {', '.join(POOLS)}")
        kind = "push" if cfg.net == "dipn" else "grasp"
        factory = generator_factory or (lambda k, c: datagen._Generator(k, c))
        self.gen = factory(kind, gen_config(cfg, d.gen_seed))
        self.fields = needed_fields(cfg.net)
        self.pool = [list(x) for x in POOLS[d.gen_pool].slots]
        self.batch_size = cfg.train.batch_size
        self.eval_n = d.eval_samples
        self.gen_batch, self.skip = 0, 0
        self.buffer: list[tuple[int, int, dict]] = []
        # Successes and samples handed out so far, after each chunk, with the chunk's first
        # step. The prefetch thread runs ahead, so the rate is read up to a given step (a
        # bisection); a resumed run starts from the saved totals.
        self._rate: list[tuple[int, int]] = []  # (successes, samples) so far, after each chunk
        self._rate_steps: list[int] = []  # each chunk's first step (appended after _rate)
        self._rate_base = (0, 0)

    def _fill(self, n: int) -> None:
        while len(self.buffer) < n:
            fields, reasons = self.gen(self.gen_batch)
            for p in np.flatnonzero(reasons == 0):
                if p >= self.skip:
                    self.buffer.append((self.gen_batch, int(p), {k: fields[k][p] for k in self.fields}))
            self.skip = 0
            self.gen_batch += 1

    def chunk(self, step: int, num_steps: int) -> dict:
        n = num_steps * self.batch_size
        self._fill(n)
        take, self.buffer = self.buffer[:n], self.buffer[n:]
        if "success" in self.fields:
            k0, n0 = self._rate[-1] if self._rate else (0, 0)
            k = int(sum(float(t[2]["success"]) > 0.5 for t in take))
            self._rate.append((k0 + k, n0 + len(take)))
            self._rate_steps.append(step)
        out = {k: np.stack([t[2][k] for t in take]) for k in self.fields}
        return {k: v.reshape((num_steps, self.batch_size) + v.shape[1:]) for k, v in out.items()}

    def frontier(self) -> dict:
        if self.buffer:
            return {"gen_batch": self.buffer[0][0], "skip": self.buffer[0][1]}
        return {"gen_batch": self.gen_batch, "skip": 0}

    def _counts(self, step: int) -> tuple[int, int]:
        """(successes, samples) of the training chunks that start before ``step``."""
        steps = self._rate_steps  # the prefetch thread may append meanwhile: read below len(steps)
        i = bisect.bisect_left(steps, step, 0, len(steps))  # chunks [:i] start before step
        k, n = self._rate[i - 1] if i else (0, 0)
        return self._rate_base[0] + k, self._rate_base[1] + n

    def position(self, step: int) -> dict:
        pos = dict(step=step, **self.frontier())
        if "success" in self.fields:
            pos["successes"], pos["samples"] = self._counts(step)
        return pos

    def restore_position(self, pos: dict) -> None:
        self.gen_batch, self.skip, self.buffer = int(pos["gen_batch"]), int(pos["skip"]), []
        self._rate, self._rate_steps = [], []
        self._rate_base = (int(pos.get("successes", 0)), int(pos.get("samples", 0)))

    def eval_data(self) -> dict:
        rows: list[dict] = []
        b = EVAL_BATCH_OFFSET
        while len(rows) < self.eval_n:
            fields, reasons = self.gen(b)
            rows += [{k: fields[k][p] for k in self.fields} for p in np.flatnonzero(reasons == 0)]
            b += 1
        rows = rows[: self.eval_n]
        return {k: np.stack([r[k] for r in rows]) for k in self.fields}

    def train_positive_rate(self, step: int | None = None) -> float | None:
        """Success rate of the training samples before ``step`` (None: all handed out so far)."""
        k, n = self._counts(step if step is not None else 2**62)
        return k / n if n else None


def open_dataset(folder: str, net: str, verify: bool = False):
    """Open a datagen folder for ``net``; every problem is one TrainError naming the folder."""
    from mjx_clutter import dataset as ds

    kind = "push" if net == "dipn" else "grasp"
    if not os.path.isdir(folder):
        raise TrainError(f"dataset folder {folder!r} does not exist (generate it with "
                         f"`python -m mjx_clutter.datagen {kind} --out {folder}` or pass --data.on-the-fly)")
    try:
        d = ds.Dataset(folder, verify_checksums=verify)
    except ds.DatasetError as e:
        raise TrainError(f"dataset {folder!r} cannot be read: {e}") from None
    except (OSError, ValueError) as e:
        raise TrainError(f"dataset {folder!r} is corrupt: {type(e).__name__}: {e}") from None
    if d.manifest.get("kind") != kind:
        raise TrainError(f"{folder}: holds {d.manifest.get('kind')!r} samples; {net.upper()} trains on "
                         f"{kind} data")
    if len(d) == 0:
        raise TrainError(f"{folder}: the dataset has no samples yet")
    from mjx_clutter.dataset_images import is_stripped, restore_hint

    if is_stripped(d.manifest):
        raise TrainError(restore_hint(folder))
    missing = sorted(set(needed_fields(net)) - set(d.fields))
    if missing:
        raise TrainError(f"{folder}: fields {missing} are missing (expected the datagen {kind} format)")
    return d


def make_source(cfg: Config, generator_factory: Callable | None = None):
    if cfg.data.on_the_fly:
        return OnTheFlySource(cfg, generator_factory)
    return FolderSource(cfg)


class Prefetcher:
    """Background thread producing ``source.chunk`` for consecutive chunks (order preserved)."""

    def __init__(self, source, start_step: int, chunk_steps: int, end_step: int, depth: int):
        self.q: queue.Queue = queue.Queue(maxsize=max(depth, 1))
        self.stop = threading.Event()

        def work():
            try:
                for s in range(start_step, end_step, chunk_steps):
                    if self.stop.is_set():
                        return
                    item = (s, source.chunk(s, chunk_steps), source.position(s + chunk_steps))
                    while not self.stop.is_set():
                        try:
                            self.q.put(item, timeout=0.1)
                            break
                        except queue.Full:
                            continue
            except BaseException as e:  # surfaced in the consumer
                self.q.put(e)

        self.thread = threading.Thread(target=work, daemon=True)
        self.thread.start()

    def get(self):
        item = self.q.get()
        if isinstance(item, BaseException):
            raise item
        return item

    def close(self):
        self.stop.set()
        self.thread.join(timeout=30)
