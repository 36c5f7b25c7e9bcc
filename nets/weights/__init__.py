"""Shipped network weights (``nets.checkpoint`` format), loadable on CPU with no download.

    from nets import weights
    gn_params, gn_cfg = weights.load_default("gn")
    dipn_params, dipn_cfg = weights.load_default("dipn")

These are small models trained on this repository's CPU-generated data (see docs/model_card.md);
a GPU training run of the paper-size presets will replace them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

WEIGHTS_DIR = Path(__file__).resolve().parent
DEFAULTS = {"gn": "gn_cpu", "dipn": "dipn_cpu"}


def path_of(name: str) -> Path:
    """Folder of a shipped checkpoint (``gn_cpu``, ``dipn_cpu``)."""
    return WEIGHTS_DIR / name


def available() -> list[str]:
    """Names of the shipped checkpoints."""
    return sorted(p.name for p in WEIGHTS_DIR.iterdir() if (p / "config.json").exists())


def load_default(net: Literal["gn", "dipn"]) -> tuple[Any, Any]:
    """(params, config) of the default shipped GN or DIPN (``nets.checkpoint.restore_checkpoint``)."""
    from nets.checkpoint import CheckpointError, restore_checkpoint

    if net not in DEFAULTS:
        raise ValueError(f"net must be one of {sorted(DEFAULTS)}, got {net!r}")
    p = path_of(DEFAULTS[net])
    if not (p / "config.json").exists():
        raise CheckpointError(f"no shipped {net} weights at {p} (train them with "
                              f"`python train.py --preset {net}-cpu` and copy export/v0 there)")
    return restore_checkpoint(p)


def load_metadata(net: Literal["gn", "dipn"]) -> dict:
    """The metadata stored with a shipped checkpoint (training steps, held-out metrics)."""
    from nets.checkpoint import read_checkpoint_info

    return read_checkpoint_info(path_of(DEFAULTS[net]))["metadata"]
