"""Data-parallel training over devices and processes with ``jax.sharding``.

One 1-D mesh axis ``data`` spans ``devices`` local devices of every process (multi-host:
``jax.distributed``). The train state and hyper-parameters are replicated; each minibatch is split
along its sample axis, so XLA all-reduces the gradient of the batch-mean loss. The global batch,
and so the trained result up to float summation order, does not depend on the device count.

    python train.py --preset dipn-paper --data.folder data/push                  # every local GPU
    python train.py ... --parallel.devices 1                                     # one device
    # two hosts (or two processes on one machine), the same command on each:
    python train.py ... --parallel.coordinator host0:1234 --parallel.num-processes 2 --parallel.process-id {0,1}

Every process reads the same global minibatch indices from a shared dataset folder and puts its
own slice on its devices; only process 0 writes logs, checkpoints and exports.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from mjx_clutter import distributed


@dataclasses.dataclass(frozen=True)
class ParallelConfig:
    devices: int = 0         # data-parallel devices of each process; 0 = all local devices
    coordinator: str = ""    # multi-host: host:port of process 0 (jax.distributed); empty = one process
    num_processes: int = 1   # multi-host: number of processes (used with --parallel.coordinator)
    process_id: int = 0      # multi-host: this process's index, 0 .. num-processes - 1 (0 writes)


class ParallelError(ValueError):
    pass


def initialize(p: ParallelConfig) -> None:
    """Start ``jax.distributed`` when a coordinator is given (once per process)."""
    try:
        distributed.initialize(p.coordinator, p.num_processes, p.process_id, "--parallel.")
    except ValueError as e:
        raise ParallelError(str(e)) from None


@dataclasses.dataclass(frozen=True)
class DataParallel:
    """The mesh and the placement helpers of one run."""

    mesh: Mesh

    @property
    def num_devices(self) -> int:
        return self.mesh.devices.size

    @property
    def process_index(self) -> int:
        return jax.process_index()

    @property
    def process_count(self) -> int:
        return jax.process_count()

    @property
    def is_main(self) -> bool:
        return self.process_index == 0

    @property
    def replicated(self) -> NamedSharding:
        return NamedSharding(self.mesh, PartitionSpec())

    def batch_sharding(self, axis: int) -> NamedSharding:
        return NamedSharding(self.mesh, PartitionSpec(*([None] * axis), "data"))

    def replicate(self, tree: Any) -> Any:
        """Host or device arrays (equal in every process) -> arrays replicated on the mesh."""
        s = self.replicated
        if self.process_count == 1:
            return jax.device_put(tree, s)
        return jax.tree.map(lambda x: jax.make_array_from_process_local_data(s, np.asarray(x)), tree)

    def shard(self, tree: Any, axis: int) -> Any:
        """Global host arrays (the same in every process) -> arrays split along ``axis`` over the
        mesh; each process uploads only its slice."""
        s = self.batch_sharding(axis)
        if self.process_count == 1:
            return jax.device_put(tree, s)

        def one(x):
            x = np.asarray(x)
            n = x.shape[axis] // self.process_count
            local = np.take(x, np.arange(self.process_index * n, (self.process_index + 1) * n), axis=axis)
            return jax.make_array_from_process_local_data(s, local, x.shape)

        return jax.tree.map(one, tree)



def local_copy(tree: Any) -> Any:
    """Replicated (possibly multi-process) arrays -> their copy on this process's first device."""
    return jax.tree.map(lambda x: x.addressable_data(0) if isinstance(x, jax.Array) else x, tree)


def host_copy(tree: Any) -> Any:
    """Replicated arrays -> numpy (this process's copy)."""
    return jax.tree.map(np.asarray, local_copy(tree))


def make_data_parallel(p: ParallelConfig, global_batch: int) -> DataParallel:
    """The ``data`` mesh of ``p.devices`` local devices per process; the global batch must split
    evenly over all of them."""
    try:
        n = len(distributed.local_devices(p.devices, "--parallel.devices"))
    except ValueError as e:
        raise ParallelError(str(e)) from None
    per_process = {}
    for d in jax.devices():
        per_process.setdefault(d.process_index, []).append(d)
    devices = [d for pi in sorted(per_process) for d in sorted(per_process[pi], key=lambda d: d.id)[:n]]
    if global_batch % len(devices):
        raise ParallelError(f"--train.batch-size {global_batch} must be a multiple of the {len(devices)} "
                            f"data-parallel devices (set --parallel.devices or the batch size)")
    return DataParallel(Mesh(np.array(devices), ("data",)))
