"""Pieces the benchmark scripts share: synthetic training batches, the machine record, the JSON
output. Importing this module does not touch the JAX backend."""

from __future__ import annotations

import json
import os
import platform


def synthetic_chunk(net: str, t: int, b: int, num_slots: int) -> dict:
    """{field: [t, b, ...]} synthetic batches in the datagen format, the fields ``net`` trains on."""
    from nets.train_data import needed_fields
    from nets.train_synthetic import grasp_fields, push_fields

    f = push_fields(t * b, num_slots) if net == "dipn" else grasp_fields(t * b, num_slots)
    return {k: f[k].reshape((t, b) + f[k].shape[1:]) for k in needed_fields(net)}


def machine_info(**extra) -> dict:
    """The first JAX device, the CPU and the jax version (plus ``extra`` fields)."""
    import jax

    dev = jax.devices()[0]
    return dict(platform=dev.platform, device=str(dev.device_kind), **extra, cpu_count=os.cpu_count(),
                processor=platform.processor() or platform.machine(), jax=jax.__version__)


def machine_line(info: dict, what: str) -> str:
    """The header line a bench prints above its table: ``# device (platform), N CPU cores, jax V; what``."""
    return f"# {info['device']} ({info['platform']}), {info['cpu_count']} CPU cores, jax {info['jax']}; {what}"


def emit(result: dict, path: str | None) -> None:
    """Print ``result`` as one JSON line and also write it to ``path`` if given."""
    print(json.dumps(result))
    if path:
        with open(path, "w") as f:
            json.dump(result, f, indent=1)
