"""Field-by-field differences of two nested config dicts (as saved vs as now), for resume refusals.

One rule for every resume (datagen into a folder, train.py into a run, evaluate.py --resume):
:func:`resume_differences` ignores the caller's free settings (those that do not change the
result) and reads a field the saved config lacks (added to the config classes after it was saved)
as that field's default, or as its ``legacy`` value where things were made otherwise before the
field existed.
"""

from __future__ import annotations

import json
from collections.abc import Iterable


def changed_fields(old: dict, new: dict, prefix: str = "") -> list[tuple[str, str, str]]:
    """(dotted field, repr in ``old``, repr in ``new``) for every field that differs, nested dicts
    field by field, sorted by name; a field one side lacks shows as ``(not set)``."""
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += changed_fields(a, b, f"{prefix}{k}.")
        elif k not in old or k not in new or a != b:
            out.append((prefix + k, repr(a) if k in old else "(not set)", repr(b) if k in new else "(not set)"))
    return out


def with_defaults(saved: dict, defaults: dict) -> dict:
    """``saved`` with every field it lacks, at any depth, taken from ``defaults``."""
    out = dict(saved)
    for k, v in defaults.items():
        if k not in out:
            out[k] = v
        elif isinstance(out[k], dict) and isinstance(v, dict):
            out[k] = with_defaults(out[k], v)
    return out


def resume_differences(saved: dict, now: dict, defaults: dict | None = None,
                       free: Iterable[str] = (), legacy: dict | None = None) -> list[tuple[str, str, str]]:
    """:func:`changed_fields` of a saved config and the one asked for now, as a resume sees them:
    top-level keys in ``free`` play no part, and fields ``saved`` lacks count as in ``legacy`` (the
    values things were made with before those top-level fields existed; only fields ``now`` has),
    else as in ``defaults``. All are compared as JSON would store them (tuples as lists, other
    objects as ``str``)."""
    saved, now, defaults = (json.loads(json.dumps(d, default=str)) for d in (saved, now, defaults or {}))
    free = set(free)
    saved = with_defaults(saved, {k: v for k, v in (legacy or {}).items() if k in now})
    saved = with_defaults(saved, defaults)
    return changed_fields({k: v for k, v in saved.items() if k not in free},
                          {k: v for k, v in now.items() if k not in free})
