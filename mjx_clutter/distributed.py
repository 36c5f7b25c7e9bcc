"""Devices and processes shared by data generation and training: the local devices a job splits
its batches over, and the ``jax.distributed`` start-up of a multi-host job."""

from __future__ import annotations

import jax


def local_devices(n: int, flag: str) -> list:
    """The first ``n`` local devices (0 = all); ``flag`` names the option in the error."""
    local = jax.local_devices()
    if not 0 <= n <= len(local):
        raise ValueError(f"{flag} {n}: this process has {len(local)} {local[0].platform} device(s)")
    return local[:n or None]


def initialize(coordinator: str, num_processes: int, process_id: int, flag_prefix: str = "--") -> None:
    """Start ``jax.distributed`` when a coordinator (host:port of process 0) is given, once per process."""
    if not coordinator:
        return
    if num_processes < 1 or not 0 <= process_id < num_processes:
        raise ValueError(f"{flag_prefix}process-id {process_id} must be in [0, {flag_prefix}num-processes "
                         f"{num_processes})")
    if not jax.distributed.is_initialized():
        jax.distributed.initialize(coordinator, num_processes=num_processes, process_id=process_id)
