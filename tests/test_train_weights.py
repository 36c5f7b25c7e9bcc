"""Shipped weights (nets/weights): load on CPU, configs match, outputs finite, files small."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nets import weights

MAX_BYTES = 16 * 2**20


@pytest.mark.parametrize("net", ["gn", "dipn"])
def test_shipped_weights_load_and_run(net):
    if weights.DEFAULTS[net] not in weights.available():
        pytest.skip(f"no shipped {net} weights")
    size = sum(f.stat().st_size for f in weights.path_of(weights.DEFAULTS[net]).rglob("*") if f.is_file())
    assert size <= MAX_BYTES
    params, cfg = weights.load_default(net)
    meta = weights.load_metadata(net)
    assert meta["step"] > 0
    from mjx_clutter.types import Obs

    s = 224
    depth = jnp.zeros((s, s)).at[100:130, 90:110].set(0.05)
    seg = jnp.zeros((s, s), jnp.int32).at[100:130, 90:110].set(1)
    colour = jnp.broadcast_to(jnp.where(seg[..., None] > 0, 200, 0), (s, s, 3)).astype(jnp.uint8)
    obs = Obs(colour=colour, depth=depth, seg=seg)
    if net == "gn":
        from nets import gn

        q = jax.jit(lambda p: gn.executed_grasp_q(p, obs, jnp.asarray(3), jnp.asarray([115, 100]), config=cfg))(params)
        assert q.shape == (2,) and np.all(np.isfinite(np.asarray(q)))
    else:
        from mjx_clutter.types import PushAction
        from nets import dipn

        push = PushAction.make(jnp.asarray([0.0, 0.0]), 0.3)
        active = jnp.asarray([True, False, False])
        d = jax.jit(lambda p: dipn.predict_world_deltas(p, obs, active, push, config=cfg))(params)
        assert d.shape == (3, 3) and np.all(np.isfinite(np.asarray(d)))
        assert np.all(np.asarray(d)[1:] == 0)


@pytest.mark.parametrize("name", weights.available())
def test_every_shipped_checkpoint_is_small_and_loads(name):
    from nets.checkpoint import restore_checkpoint

    files = [f for f in weights.path_of(name).rglob("*") if f.is_file()]
    assert files and max(f.stat().st_size for f in files) <= MAX_BYTES
    params, cfg = restore_checkpoint(weights.path_of(name))
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(params))
