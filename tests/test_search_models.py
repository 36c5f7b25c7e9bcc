"""The real nets/ wired into the VFT planner (tiny random networks, one decision)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from search.planners import PUSH, PlannerHParams, make_vft_planner
from search.tree import SearchConfig, SearchHParams

nets_gn = pytest.importorskip("nets.gn")
nets_dipn = pytest.importorskip("nets.dipn")


def test_vft_planner_with_real_nets():
    from search.models import init_net_params, make_net_fns
    import test_search_planners as scenes

    gn_cfg = nets_gn.GNConfig.tiny(image_size=224, padded_size=320)
    dipn_cfg = nets_dipn.DIPNConfig.small()
    nets = make_net_fns(gn_cfg, dipn_cfg)
    params = init_net_params(jax.random.key(0), gn_cfg, dipn_cfg, num_slots=3)
    obs, active = scenes.CROWDED
    plan = jax.jit(make_vft_planner(nets, 4, SearchConfig(num_iterations=2, max_depth=2)))
    # random nets give arbitrary Q: thresholds high so that the search must run and expand
    hp = PlannerHParams.vft(grasp_q_threshold=1e9, search=SearchHParams.vft(terminal_q=1e9))
    out = plan(params, jax.random.key(0), obs, active, 0, hp)
    assert bool(out.info["searched"])
    assert np.isfinite(float(out.q)) and np.isfinite(float(out.info["value"]))
    if int(out.kind) == PUSH:
        assert int(np.asarray(out.info["root_visits"]).sum()) == 2
