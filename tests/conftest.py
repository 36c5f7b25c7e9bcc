"""Test-wide settings: CPU, a persistent compilation cache, strict shapes."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402

_CACHE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".jax_cache")
jax.config.update("jax_compilation_cache_dir", os.environ.get("JAX_COMPILATION_CACHE_DIR", _CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_world():
    from mjx_clutter.world import make_world

    return make_world("tiny")


@pytest.fixture(scope="module")
def cpu(tiny_world):
    """The C engine on the tiny pool (default primitives), closed after the module."""
    from mjx_clutter.sim_cpu import CpuBackend

    backend = CpuBackend(tiny_world)
    yield backend
    backend.close()


def bench_script(name: str):
    """benchmarks/<name>.py imported as a module, with benchmarks/ on sys.path as running the
    script has it (for bench_common)."""
    import importlib.util
    import pathlib
    import sys

    path = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    if str(path.parent) not in sys.path:
        sys.path.insert(0, str(path.parent))
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault(name, mod)  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def place(world, objects, target=-1):
    """Scene from [(library name, x, y, yaw)], resting flat."""
    from mjx_clutter import geometry, scenes
    from mjx_clutter import objects as objlib

    rows = []
    for i, (name, x, y, yaw) in enumerate(objects):
        spec = objlib.get(name)
        rows.append(dict(name=name, colour=geometry.TABLEAU10[i % 10], pos_m=np.array([x, y, spec.half_height_m]),
                         quat=np.asarray(geometry.quat_from_yaw(yaw)), line=i, index=i))
    return scenes.scene_from_objects(world, rows, target)
