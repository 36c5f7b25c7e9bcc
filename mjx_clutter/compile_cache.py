"""A persistent XLA compilation cache for the command-line jobs.

MJX programs take minutes to compile (the batched push: about 4 minutes on an H100), and the
jobs here are made to be rerun: a killed data-generation job resumes by running the same command,
an evaluation resumes with ``--resume``, a sweep repeats a command with other flags. With the
cache on, a rerun reads the compiled programs back instead of compiling them again.

    from mjx_clutter.compile_cache import enable_compile_cache
    enable_compile_cache()   # first thing in a job's main()

Where it goes: ``$MJX_CLUTTER_COMPILE_CACHE`` if set to a folder (``off`` or ``0``: no cache), else
``$XDG_CACHE_HOME/mjx_clutter/jax`` (``~/.cache/mjx_clutter/jax``). Capped at 4 GiB (jax evicts the
least recently used entries) where the ``filelock`` package is installed, which jax needs for a
cap, unless ``JAX_COMPILATION_CACHE_MAX_SIZE`` says otherwise; unbounded without it. A cache
folder jax already has (``JAX_COMPILATION_CACHE_DIR``, or set in code, as the tests do) is left as
it is. Programs with host callbacks (the planner's per-episode progress in ``evaluate.py``) are
not cached by jax. Like any jax compilation cache the folder is trusted code: keep it where only
you can write.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from collections.abc import Mapping

import jax

MAX_BYTES = 4 * 2**30  # cap on the default cache (jax evicts least recently used entries)
OFF = ("off", "0", "none", "false")


def can_cap() -> bool:
    """Whether jax can bound the cache's size here (it needs the ``filelock`` package for that;
    without it a size cap makes every cache read fail)."""
    return importlib.util.find_spec("filelock") is not None


def default_cache_dir(environ: Mapping[str, str] = os.environ) -> str:
    """``$XDG_CACHE_HOME/mjx_clutter/jax``, or ``~/.cache/mjx_clutter/jax``."""
    root = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(root, "mjx_clutter", "jax")


def enable_compile_cache(environ: Mapping[str, str] = os.environ) -> str | None:
    """Turn on jax's persistent compilation cache for this process; returns its folder, or None
    when it stays off (``MJX_CLUTTER_COMPILE_CACHE=off``, or a folder that cannot be made: a
    warning says so, and the job runs without the cache)."""
    current = jax.config.jax_compilation_cache_dir
    if current:  # chosen already (JAX_COMPILATION_CACHE_DIR or code): not ours to move
        return current
    setting = environ.get("MJX_CLUTTER_COMPILE_CACHE", "").strip()
    if setting.lower() in OFF:
        return None
    path = os.path.expanduser(setting) if setting else default_cache_dir(environ)
    try:
        os.makedirs(path, exist_ok=True)
        if not os.access(path, os.W_OK):
            raise PermissionError(f"{path} is not writable")
    except OSError as e:
        print(f"warning: no compilation cache ({e}); set MJX_CLUTTER_COMPILE_CACHE to a writable "
              "folder, or to off", file=sys.stderr)
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    if jax.config.jax_compilation_cache_max_size < 0 and can_cap():  # unbounded unless someone chose a size
        jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    return path
