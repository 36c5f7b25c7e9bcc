"""``mujoco.mjx``, imported once with its start-up note about the optional Warp backend silenced
(the project uses MJX's JAX backend; the note only confused users)."""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401
