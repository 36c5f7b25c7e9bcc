"""Save / restore network parameters with their config (orbax + a JSON file).

Layout of a checkpoint directory::

    <path>/config.json   {"format": "mjx-clutter-nets", "version": 1, "kind": "GNConfig",
                          "config": {...dataclass fields...}, "metadata": {...}}
    <path>/params/       orbax StandardCheckpointer tree of float arrays

``config.json`` is written last, so its presence marks a complete checkpoint. Restoring builds the
abstract parameter tree from the stored config (``jax.eval_shape``, nothing allocated), checks it
against the stored array metadata, and restores into it. Every failure is a ``CheckpointError``
naming the file and what was expected.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from nets.dipn import DIPNConfig, abstract_dipn_params
from nets.gn import GNConfig, abstract_gn_params

FORMAT = "mjx-clutter-nets"
VERSION = 1
CONFIG_FILE = "config.json"
PARAMS_DIR = "params"

# kind name -> (config class, abstract params builder)
KINDS: dict[str, tuple[type, Callable[[Any], Any]]] = {
    "GNConfig": (GNConfig, abstract_gn_params),
    "DIPNConfig": (DIPNConfig, abstract_dipn_params),
}


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt, or does not match what the caller expects."""


def _kind_of(config: Any) -> str:
    for name, (cls, _) in KINDS.items():
        if type(config) is cls:
            return name
    raise CheckpointError(f"cannot checkpoint a config of type {type(config).__name__}: "
                          f"expected one of {sorted(KINDS)}")


def _to_tuple(v):
    return tuple(_to_tuple(x) for x in v) if isinstance(v, list) else v


def config_to_dict(config: Any) -> dict:
    return dataclasses.asdict(config)


def config_from_dict(kind: str, d: dict, source: str = "config") -> Any:
    """Rebuild a config dataclass; unknown fields or invalid values raise ``CheckpointError``."""
    if kind not in KINDS:
        raise CheckpointError(f"{source}: unknown network kind {kind!r}, expected one of {sorted(KINDS)}")
    cls = KINDS[kind][0]
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise CheckpointError(f"{source}: unknown {kind} field(s) {unknown}; known fields: {sorted(names)}")
    try:
        return cls(**{k: _to_tuple(v) for k, v in d.items()})
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{source}: invalid {kind}: {e}") from None


def _paths(tree: Any) -> dict[str, Any]:
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {"/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path): leaf for path, leaf in flat}


def _check_tree(params: Any, abstract: Any, where: str) -> None:
    """Raise CheckpointError listing missing / extra / wrong-shape leaves of ``params``."""
    got, want = _paths(params), _paths(abstract)
    missing = sorted(set(want) - set(got))
    extra = sorted(set(got) - set(want))
    shapes = [f"{k}: {tuple(got[k].shape)} != expected {tuple(want[k].shape)}"
              for k in sorted(set(got) & set(want)) if tuple(got[k].shape) != tuple(want[k].shape)]
    if missing or extra or shapes:
        lines = [f"{where} does not match the config's parameter tree:"]
        for title, items in (("missing", missing), ("unexpected", extra), ("shape", shapes)):
            if items:
                more = " ..." if len(items) > 5 else ""
                lines.append(f"  {title} ({len(items)}): " + "; ".join(items[:5]) + more)
        raise CheckpointError("\n".join(lines))


def save_checkpoint(path: str | os.PathLike, params: Any, config: Any, *,
                    metadata: dict | None = None, overwrite: bool = False) -> Path:
    """Write ``params`` (the tree from ``init_gn`` / ``init_dipn`` or training) and ``config``.

    metadata: extra JSON-serialisable info (step, dataset, metrics). Refuses to overwrite an
    existing checkpoint unless ``overwrite``. Returns the absolute path.
    """
    import orbax.checkpoint as ocp

    path = Path(path).absolute()
    kind = _kind_of(config)
    _check_tree(params, KINDS[kind][1](config), "params to save")
    if (path / CONFIG_FILE).exists() or (path / PARAMS_DIR).exists():
        if not overwrite:
            raise CheckpointError(f"{path} already holds a checkpoint (pass overwrite=True to replace it)")
        if (path / CONFIG_FILE).exists():
            (path / CONFIG_FILE).unlink()
    path.mkdir(parents=True, exist_ok=True)
    payload = {"format": FORMAT, "version": VERSION, "kind": kind, "config": config_to_dict(config),
               "metadata": metadata or {}}
    text = json.dumps(payload, indent=2, sort_keys=True)  # fail before writing arrays if not JSON
    ckptr = ocp.StandardCheckpointer()
    ckptr.save(path / PARAMS_DIR, jax.tree.map(np.asarray, params), force=overwrite)
    ckptr.wait_until_finished()
    tmp = path / (CONFIG_FILE + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path / CONFIG_FILE)
    return path


def read_checkpoint_info(path: str | os.PathLike) -> dict:
    """The parsed ``config.json`` of a checkpoint (validated format; config left as a dict)."""
    path = Path(path).absolute()
    cfile = path / CONFIG_FILE
    if not path.exists():
        raise CheckpointError(f"no checkpoint at {path}: the directory does not exist")
    if not cfile.exists():
        hint = " (params/ exists: the save was interrupted?)" if (path / PARAMS_DIR).exists() else ""
        raise CheckpointError(f"no checkpoint at {path}: {CONFIG_FILE} is missing{hint}")
    try:
        info = json.loads(cfile.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{cfile}: corrupt JSON ({e})") from None
    if not isinstance(info, dict) or info.get("format") != FORMAT:
        raise CheckpointError(f"{cfile}: not an {FORMAT} checkpoint (missing \"format\": \"{FORMAT}\")")
    if info.get("version") != VERSION:
        raise CheckpointError(
            f"{cfile}: checkpoint version {info.get('version')!r}, this code reads {VERSION}")
    if "kind" not in info or not isinstance(info.get("config"), dict):
        raise CheckpointError(f"{cfile}: needs \"kind\" and a \"config\" object")
    return info


def load_config(path: str | os.PathLike) -> Any:
    """The config dataclass stored in a checkpoint."""
    info = read_checkpoint_info(path)
    return config_from_dict(info["kind"], info["config"], str(Path(path).absolute() / CONFIG_FILE))


def restore_checkpoint(path: str | os.PathLike, expected_config: Any | None = None) -> tuple[Any, Any]:
    """Restore ``(params, config)``.

    expected_config: if given, the stored config must equal it (else ``CheckpointError`` listing
    the differing fields). A stored config of another kind (GN vs DIPN) is also an error.
    """
    import orbax.checkpoint as ocp

    path = Path(path).absolute()
    config = load_config(path)
    if expected_config is not None:
        if type(expected_config) is not type(config):
            raise CheckpointError(f"{path} holds a {type(config).__name__}, expected a "
                                  f"{type(expected_config).__name__}")
        if expected_config != config:
            a, b = config_to_dict(config), config_to_dict(expected_config)
            diff = [f"{k}: stored {a[k]!r} != expected {b[k]!r}" for k in a if a[k] != b[k]]
            raise CheckpointError(f"{path}: config mismatch: " + "; ".join(diff))
    pdir = path / PARAMS_DIR
    if not pdir.exists():
        raise CheckpointError(f"{path}: {PARAMS_DIR}/ is missing")
    abstract = KINDS[_kind_of(config)][1](config)
    ckptr = ocp.StandardCheckpointer()
    try:
        meta = ckptr.metadata(pdir).item_metadata
        stored = None if meta is None else meta.tree
    except Exception as e:  # orbax raises many types for unreadable metadata
        raise CheckpointError(f"{pdir}: unreadable parameter metadata ({type(e).__name__}: {e})") from None
    if stored is None:
        raise CheckpointError(f"{pdir}: the orbax metadata is missing or corrupt (not a complete save?)")
    _check_tree(stored, abstract, f"{pdir}")
    try:
        params = ckptr.restore(pdir, abstract)
    except Exception as e:
        raise CheckpointError(f"{pdir}: could not read the parameter arrays "
                              f"({type(e).__name__}: {str(e).splitlines()[0][:300]})") from None
    return params, config
