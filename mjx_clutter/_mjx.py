"""``mujoco.mjx`` and the internal MJX modules the project's collision and profiling code uses,
imported once with MJX's start-up note about the optional Warp backend silenced (the project uses
MJX's JAX backend; the note only confused users). Import MJX from here, never directly: the first
import of any ``mujoco.mjx`` module prints the note."""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401
    from mujoco.mjx._src import collision_driver, constraint, forward, smooth, solver  # noqa: F401
