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


def shipped_nets(what: str, weights: str = "auto"):
    """(NetParams, GN config, DIPN config) of the nets in nets/weights, what evaluate.py runs, or
    of ``weights`` as ``evaluate.py --weights`` reads it (a checkpoint folder replaces the shipped
    net of its kind); ``what`` names the option or script in the error when one of the two is missing."""
    from nets.checkpoint import restore_checkpoint
    from search.evaluation import resolve_weights
    from search.models import NetParams

    dirs = resolve_weights(weights)
    if set(dirs) != {"gn", "dipn"}:
        raise SystemExit(f"{what}: nets/weights holds {sorted(dirs)}, not gn and dipn")
    (gn_params, gn_cfg), (dipn_params, dipn_cfg) = (restore_checkpoint(dirs[n]) for n in ("gn", "dipn"))
    return NetParams(gn=gn_params, dipn=dipn_params), gn_cfg, dipn_cfg


def packed_row_scene(num_slots: int, num_objects: int = 8):
    """(Obs, active [num_slots]) of a synthetic scene: two rows of 25 x 25 px boxes, 4.5 cm tall,
    ``min(num_slots, num_objects)`` of them in slots 0, 1, ...; the search benches plan on it
    with slot 0 as the target."""
    import jax.numpy as jnp
    import numpy as np

    from mjx_clutter import geometry
    from mjx_clutter.types import Obs

    h = geometry.IMAGE_SIZE
    seg = np.zeros((h, h), np.int32)
    depth = np.zeros((h, h), np.float32)
    colour = np.zeros((h, h, 3), np.uint8)
    n_obj = min(num_slots, num_objects)
    for i in range(n_obj):
        r0, c0 = 90 + 26 * (i // 4), 60 + 26 * (i % 4)
        seg[r0:r0 + 25, c0:c0 + 25] = i + 1
        depth[r0:r0 + 25, c0:c0 + 25] = 0.045
        colour[r0:r0 + 25, c0:c0 + 25] = geometry.TABLEAU10[i % 10]
    return Obs(jnp.asarray(colour), jnp.asarray(depth), jnp.asarray(seg)), jnp.arange(num_slots) < n_obj


def planned_scene(num_slots: int, compact: bool = True):
    """``packed_row_scene(num_slots)`` as a planner sees it: on its occupied slots only when
    ``compact`` (``search.slots``, what evaluate.py plans on), else on all ``num_slots``."""
    from search.slots import compact_inputs

    obs, active = packed_row_scene(num_slots)
    if not compact:
        return obs, active
    return compact_inputs(obs, active, int(active.sum()))[:2]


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
