"""mjx_clutter.compile_cache: where the command-line jobs keep compiled programs."""

from __future__ import annotations

import contextlib

import jax
import pytest

from mjx_clutter.compile_cache import MAX_BYTES, can_cap, default_cache_dir, enable_compile_cache


@contextlib.contextmanager
def _no_cache_chosen():
    """jax with no cache folder and no size cap chosen; the test process's settings restored after."""
    saved = jax.config.jax_compilation_cache_dir, jax.config.jax_compilation_cache_max_size
    jax.config.update("jax_compilation_cache_dir", None)
    jax.config.update("jax_compilation_cache_max_size", -1)
    try:
        yield
    finally:
        jax.config.update("jax_compilation_cache_dir", saved[0])
        jax.config.update("jax_compilation_cache_max_size", saved[1])


def test_a_folder_jax_has_already_is_kept(tmp_path):
    chosen = jax.config.jax_compilation_cache_dir  # the tests' own cache (conftest.py)
    assert chosen
    assert enable_compile_cache({"MJX_CLUTTER_COMPILE_CACHE": str(tmp_path)}) == chosen
    assert jax.config.jax_compilation_cache_dir == chosen


def test_default_folder_under_xdg_cache_home_with_a_cap(tmp_path):
    with _no_cache_chosen():
        got = enable_compile_cache({"XDG_CACHE_HOME": str(tmp_path)})
        assert got == default_cache_dir({"XDG_CACHE_HOME": str(tmp_path)}) == str(tmp_path / "mjx_clutter" / "jax")
        assert (tmp_path / "mjx_clutter" / "jax").is_dir()
        assert jax.config.jax_compilation_cache_dir == got
        assert jax.config.jax_compilation_cache_max_size == (MAX_BYTES if can_cap() else -1)


def test_env_folder_and_off(tmp_path):
    with _no_cache_chosen():
        assert enable_compile_cache({"MJX_CLUTTER_COMPILE_CACHE": "off"}) is None
        assert jax.config.jax_compilation_cache_dir is None
        folder = tmp_path / "cc"
        assert enable_compile_cache({"MJX_CLUTTER_COMPILE_CACHE": str(folder)}) == str(folder)
        assert folder.is_dir() and jax.config.jax_compilation_cache_dir == str(folder)


def test_a_folder_that_cannot_be_made_warns_and_stays_off(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with _no_cache_chosen():
        assert enable_compile_cache({"MJX_CLUTTER_COMPILE_CACHE": str(blocker / "jax")}) is None
        assert jax.config.jax_compilation_cache_dir is None
    assert "no compilation cache" in capsys.readouterr().err


@pytest.mark.parametrize("value", ["OFF", "0", "none"])
def test_off_spellings(value):
    with _no_cache_chosen():
        assert enable_compile_cache({"MJX_CLUTTER_COMPILE_CACHE": value}) is None


def test_programs_compiled_after_it_land_in_the_folder(tmp_path):
    """In a fresh process that has compiled before the call (as importing the package does), the
    next program compiled is written to the cache folder."""
    import subprocess
    import sys

    code = (
        "import jax, jax.numpy as jnp\n"
        "jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.0)\n"
        "jax.jit(lambda x: x * 2.0)(jnp.ones(3)).block_until_ready()  # jax decides about the cache here\n"
        "from mjx_clutter.compile_cache import enable_compile_cache\n"
        "print(enable_compile_cache())\n"
        "jax.jit(lambda x: jnp.cos(x) * 3.0)(jnp.ones(5)).block_until_ready()\n"
    )
    folder = tmp_path / "cc"
    env = {**__import__("os").environ, "MJX_CLUTTER_COMPILE_CACHE": str(folder), "JAX_PLATFORMS": "cpu"}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(folder)
    assert any(p.name.startswith("jit_") for p in folder.iterdir()), sorted(p.name for p in folder.iterdir())
