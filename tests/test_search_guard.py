"""search.guard.when: lax.cond unbatched; under vmap a select that leaves unbatched operands
(the nets' parameters) unbatched, so no convolution gets a per-episode kernel."""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np

from search.guard import when

W = jax.random.normal(jax.random.key(0), (3, 3, 4, 8))


def _net(w, x):
    return jax.lax.conv_general_dilated(x[None], w, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))[0]


def _looped(x, p, guard):
    """when / lax.cond inside a fori_loop body, closing over W and the batched x."""
    def body(i, acc):
        if guard == "when":
            return acc + when(p, lambda: _net(W, x * (i + 1)))
        return acc + jax.lax.cond(p, lambda: _net(W, x * (i + 1)), lambda: jnp.zeros((6, 6, 8)))
    return jax.lax.fori_loop(0, 3, body, jnp.zeros((6, 6, 8)))


def _groups(fn, *args):
    return sorted({int(g) for g in re.findall(r"feature_group_count = (\d+)", jax.jit(fn).lower(*args).as_text())})


def test_when_equals_cond_and_keeps_kernels_unbatched_under_vmap():
    x = jax.random.normal(jax.random.key(1), (5, 6, 6, 4))
    p = jnp.array([True, False, True, True, False])
    ref = jax.vmap(lambda a, b: _looped(a, b, "cond"))
    got = jax.vmap(lambda a, b: _looped(a, b, "when"))
    np.testing.assert_allclose(np.asarray(jax.jit(got)(x, p)), np.asarray(jax.jit(ref)(x, p)), rtol=1e-5, atol=1e-5)
    assert np.all(np.asarray(jax.jit(got)(x, p))[~np.asarray(p)] == 0)
    assert _groups(ref, x, p) == [5]  # lax.cond broadcast the kernel: one group per episode
    assert _groups(got, x, p) == [1]
    # an unbatched predicate stays a lax.cond (the work is skipped), batched operands or not
    text = jax.jit(jax.vmap(lambda a: _looped(a, jnp.asarray(False), "when"))).lower(x).as_text()
    assert "stablehlo.case" in text or "stablehlo.if" in text
    assert float(jnp.abs(jax.jit(lambda a: _looped(a[0], jnp.asarray(True), "when"))(x)).sum()) > 0


def test_vmapped_vft_planner_has_no_grouped_convolutions():
    """The batched planner (real nets, tiny sizes): every convolution's kernel is the shared one."""
    import test_search_planners as scenes

    from mjx_clutter import geometry
    from nets.dipn import DIPNConfig, init_dipn
    from nets.gn import GNConfig, init_gn
    from search.models import NetParams, make_net_fns
    from search.planners import PlannerHParams, make_vft_planner
    from search.tree import SearchConfig, SearchHParams

    obs, active = scenes.CROWDED
    gn_cfg, dipn_cfg = GNConfig.tiny(image_size=geometry.IMAGE_SIZE, padded_size=320), DIPNConfig.small()
    params = NetParams(gn=init_gn(jax.random.key(0), gn_cfg),
                       dipn=init_dipn(jax.random.key(1), dipn_cfg, active.shape[0]))
    cfg = SearchConfig(num_iterations=2, max_depth=3, score_children="visited", rollout_candidates=2, batch_scores=True)
    plan = make_vft_planner(make_net_fns(gn_cfg, dipn_cfg), 8, cfg)
    hp = PlannerHParams.vft(search=SearchHParams.vft())
    b = 2
    bc = lambda x: jnp.broadcast_to(x, (b,) + x.shape)
    fn = jax.vmap(plan, in_axes=(None, 0, 0, 0, None, None))
    assert _groups(fn, params, jax.random.split(jax.random.key(2), b), jax.tree.map(bc, obs), bc(active), 0, hp) == [1]
