"""Field-by-field differences of two nested config dicts (as saved vs as now), for resume refusals."""

from __future__ import annotations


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
