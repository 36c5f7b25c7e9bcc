"""On-disk datasets: sharded fixed-shape arrays plus a manifest. No pickle anywhere.

Layout of a dataset folder (format version 1, see docs/data_format.md)::

    manifest.json                 config, pool, seeds, counts, per-shard checksums, format version
    shard-00000/<field>.npy       one .npy per field, leading axis = samples in the shard
    shard-00001/...

Shards are written to a temporary folder, fsynced and renamed into place, and the manifest is
replaced atomically after each shard, so a job killed at any moment leaves only whole shards
that the manifest lists (an orphaned temporary folder is ignored and overwritten). Every file
carries its SHA-256 in the manifest; :func:`open_shard` checks sizes always and hashes on
request, naming the shard and file on any mismatch.
"""

from __future__ import annotations

import hashlib
import json
import os
import queue
import shutil
import threading
from collections.abc import Callable, Iterator, Sequence
from typing import Literal, get_args

import numpy as np

FORMAT_VERSION = 1
MANIFEST = "manifest.json"


class DatasetError(ValueError):
    """A dataset folder that cannot be used; the message names the folder/shard/file."""


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _fsync_dir(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_json_atomic(path: str, obj) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(os.path.dirname(os.path.abspath(path)))


def read_manifest(folder: str) -> dict:
    path = os.path.join(folder, MANIFEST)
    if not os.path.exists(path):
        raise DatasetError(f"{folder}: no {MANIFEST} (not a dataset folder, or nothing written yet)")
    try:
        with open(path) as f:
            m = json.load(f)
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: manifest is not valid JSON ({e})") from None
    if m.get("format_version") != FORMAT_VERSION:
        raise DatasetError(f"{path}: format version {m.get('format_version')!r}, this code reads {FORMAT_VERSION}")
    return m


def write_shard(folder: str, index: int, arrays: dict[str, np.ndarray]) -> dict:
    """Write one shard atomically; returns its manifest entry (count, files with sha256/bytes)."""
    name = f"shard-{index:05d}"
    final = os.path.join(folder, name)
    tmp = os.path.join(folder, f".tmp-{name}")
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    counts = {len(a) for a in arrays.values()}
    if len(counts) != 1:
        raise ValueError(f"fields of one shard must have the same length, got {counts}")
    files = {}
    for key, arr in sorted(arrays.items()):
        p = os.path.join(tmp, f"{key}.npy")
        with open(p, "wb") as f:
            np.save(f, np.ascontiguousarray(arr), allow_pickle=False)
            f.flush()
            os.fsync(f.fileno())
        files[key] = dict(sha256=_sha256(p), bytes=os.path.getsize(p), dtype=str(arr.dtype), shape=list(arr.shape[1:]))
    _fsync_dir(tmp)
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    _fsync_dir(folder)
    return dict(name=name, count=counts.pop(), files=files)


def open_shard(folder: str, entry: dict, verify: bool = False, mmap: bool = True) -> dict[str, np.ndarray]:
    """Memory-map one shard's arrays; sizes are always checked, hashes when ``verify``."""
    out = {}
    for key, meta in entry["files"].items():
        p = os.path.join(folder, entry["name"], f"{key}.npy")
        if not os.path.exists(p):
            raise DatasetError(f"{p}: missing (listed in the manifest)")
        size = os.path.getsize(p)
        if size != meta["bytes"]:
            raise DatasetError(f"{p}: {size} bytes, the manifest says {meta['bytes']} (truncated or overwritten)")
        if verify and _sha256(p) != meta["sha256"]:
            raise DatasetError(f"{p}: checksum mismatch (corrupted)")
        try:
            arr = np.load(p, mmap_mode="r" if mmap else None, allow_pickle=False)
        except ValueError as e:
            raise DatasetError(f"{p}: not a readable .npy file ({e})") from None
        if len(arr) != entry["count"] or list(arr.shape[1:]) != meta["shape"]:
            raise DatasetError(f"{p}: shape {arr.shape} does not match the manifest")
        out[key] = arr
    return out


def verify(folder: str) -> dict:
    """Check every shard's size and checksum. Returns the manifest; raises DatasetError."""
    m = read_manifest(folder)
    for entry in m["shards"]:
        open_shard(folder, entry, verify=True)
    return m


SplitBy = Literal["index", "scene"]
SPLIT_BY: tuple[str, ...] = get_args(SplitBy)
# what the scene maker draws before any physics runs: the same scene gives the same bytes
SCENE_FIELDS = ("colour", "active")


def scene_keys(fields: dict[str, np.ndarray], seed: int = 0) -> np.ndarray:
    """[N] uint64: one key per sample from its scene's ``colour`` [N, O, 3] and ``active`` [N, O].

    Both come from the scene maker alone (object colours are drawn per scene), so every sample of
    one settled scene (``--pushes-per-scene``, ``--grasps-per-scene``) shares a key, and a folder
    remade from the same seed with other physics gives its scenes the same keys, whatever it drops.
    """
    missing = [k for k in SCENE_FIELDS if k not in fields]
    if missing:
        raise DatasetError(f"a scene split needs the fields {SCENE_FIELDS}; this dataset lacks {missing}")
    n = len(fields["active"])
    rows = np.concatenate([np.asarray(fields["colour"], np.uint8).reshape(n, -1),
                           np.asarray(fields["active"], np.uint8).reshape(n, -1)], axis=1)
    salt = int(seed).to_bytes(8, "little", signed=True)
    return np.array([int.from_bytes(hashlib.blake2b(r.tobytes(), digest_size=8, salt=salt).digest(), "little")
                     for r in rows], np.uint64)


def split_indices(n: int, holdout_fraction: float, seed: int, by: SplitBy,
                  scene_fields: Callable[[], dict[str, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """(train indices, held-out indices) of n samples, each sorted.

    by "index": ``round(n * holdout_fraction)`` samples of a seeded permutation of 0..n-1. The
    same indices for any folder of n samples, so a folder remade with other physics (which drops
    other samples) holds out other scenes: mostly scenes a net trained on the old folder saw.
    by "scene": a sample is held out when its scene's key (:func:`scene_keys`, salted with
    ``seed``) falls in the lowest ``holdout_fraction`` of the key range: whole scenes, the same ones
    in every folder made from the same generator seed; about (not exactly) that share of samples.
    A folder of two or more scenes keeps at least one scene on each side (fraction > 0).
    ``scene_fields``: a callable giving the ``SCENE_FIELDS`` of all n samples (read only for "scene").
    """
    if by not in SPLIT_BY:
        raise ValueError(f"split by must be one of {SPLIT_BY}, got {by!r}")
    if by == "index":
        perm = np.random.default_rng(seed).permutation(n)
        n_hold = int(round(n * holdout_fraction))
        return np.sort(perm[n_hold:]), np.sort(perm[:n_hold])
    keys = scene_keys(scene_fields(), seed)
    held = keys < np.uint64(min(int(holdout_fraction * 2.0**64), 2**64 - 1))
    scenes = np.unique(keys)
    if holdout_fraction > 0 and len(scenes) > 1:  # a small folder still gets a scene on each side
        if not held.any():
            held = keys == scenes[0]
        elif held.all():
            held = keys != scenes[-1]
    return np.flatnonzero(~held), np.flatnonzero(held)


class Dataset:
    """Read side of a dataset folder: shuffled minibatches streamed with a prefetch thread."""

    def __init__(self, folder: str, verify_checksums: bool = False):
        self.folder = folder
        self.manifest = read_manifest(folder)
        self.shards = [open_shard(folder, e, verify=verify_checksums) for e in self.manifest["shards"]]
        self.counts = np.array([e["count"] for e in self.manifest["shards"]], np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.counts)])
        self.fields = sorted(self.shards[0]) if self.shards else []

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def gather(self, indices: np.ndarray, fields: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Samples at global indices (any order) as a dict of arrays [len(indices), ...]
        (``fields``: only these)."""
        indices = np.asarray(indices)
        fields = self.fields if fields is None else list(fields)
        shard = np.searchsorted(self.offsets, indices, side="right") - 1
        out = {k: np.empty((len(indices),) + self.shards[0][k].shape[1:], self.shards[0][k].dtype) for k in fields}
        for s in np.unique(shard):
            sel = shard == s
            local = indices[sel] - self.offsets[s]
            order = np.argsort(local)  # sorted reads from the memory map
            for k in fields:
                out[k][np.flatnonzero(sel)[order]] = self.shards[s][k][local[order]]
        return out

    def split(self, holdout_fraction: float, seed: int = 0,
              by: SplitBy = "index") -> tuple[np.ndarray, np.ndarray]:
        """(train indices, held-out indices), a fixed random split (:func:`split_indices`)."""
        return split_indices(len(self), holdout_fraction, seed, by,
                             lambda: self.gather(np.arange(len(self)), SCENE_FIELDS))

    def batches(self, batch_size: int, seed: int = 0, indices: np.ndarray | None = None, epochs: int | None = None,
                prefetch: int = 4, drop_last: bool = True) -> Iterator[dict[str, np.ndarray]]:
        """Shuffled minibatches, each epoch a new permutation; a background thread keeps
        ``prefetch`` batches ready so the training loop does not wait on disk."""
        idx = np.arange(len(self)) if indices is None else np.asarray(indices)
        if len(idx) < batch_size and drop_last:
            raise DatasetError(f"{self.folder}: {len(idx)} samples, fewer than one batch of {batch_size}")
        q: queue.Queue = queue.Queue(maxsize=prefetch)
        stop = threading.Event()

        def work():
            rng = np.random.default_rng(seed)
            epoch = 0
            try:
                while not stop.is_set() and (epochs is None or epoch < epochs):
                    perm = rng.permutation(idx)
                    end = len(perm) - (len(perm) % batch_size if drop_last else 0)
                    for i in range(0, end, batch_size):
                        if stop.is_set():
                            return
                        q.put(self.gather(perm[i : i + batch_size]))
                    epoch += 1
            except Exception as e:  # surface reader errors in the consumer
                q.put(e)
            q.put(None)

        thread = threading.Thread(target=work, daemon=True)
        thread.start()
        try:
            while True:
                item = q.get()
                if item is None:
                    return
                if isinstance(item, Exception):
                    raise item
                yield item
        finally:
            stop.set()
            while not q.empty():
                q.get_nowait()


class ConcatDataset:
    """Dataset folders of one kind and pool read as one (``Dataset``'s read interface).

    Sample indices run through the parts in order; the fields are those every part has.
    ``split`` splits each part as that folder alone would, so scoring one of the folders by
    itself holds out the same samples.
    """

    def __init__(self, parts: Sequence[Dataset]):
        if not parts:
            raise DatasetError("ConcatDataset needs at least one dataset")
        first = parts[0]
        for p in parts[1:]:
            for key in ("kind", "pool"):
                if p.manifest.get(key) != first.manifest.get(key):
                    raise DatasetError(f"{p.folder}: {key} {p.manifest.get(key)!r} differs from {first.folder}'s "
                                       f"{first.manifest.get(key)!r}; datasets read together must share kind and pool")
        self.parts = list(parts)
        self.folder = " + ".join(p.folder for p in parts)
        self.manifest = first.manifest
        self.shards = [sh for p in parts for sh in p.shards]
        self.fields = sorted(set.intersection(*(set(p.fields) for p in parts)))
        self.starts = np.concatenate([[0], np.cumsum([len(p) for p in parts])])

    def __len__(self) -> int:
        return int(self.starts[-1])

    def gather(self, indices: np.ndarray, fields: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        indices = np.asarray(indices)
        fields = self.fields if fields is None else list(fields)
        part = np.searchsorted(self.starts, indices, side="right") - 1
        out: dict[str, np.ndarray] = {}
        for i in np.unique(part):
            sel = np.flatnonzero(part == i)
            got = self.parts[i].gather(indices[sel] - self.starts[i], fields)
            for k, v in got.items():
                if k not in out:
                    out[k] = np.empty((len(indices),) + v.shape[1:], v.dtype)
                out[k][sel] = v
        return out

    def split(self, holdout_fraction: float, seed: int = 0,
              by: SplitBy = "index") -> tuple[np.ndarray, np.ndarray]:
        pairs = [p.split(holdout_fraction, seed, by) for p in self.parts]
        return (np.concatenate([tr + s for (tr, _), s in zip(pairs, self.starts)]),
                np.concatenate([ho + s for (_, ho), s in zip(pairs, self.starts)]))
