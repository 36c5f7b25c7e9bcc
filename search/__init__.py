"""Planners: vectorised, jittable VFT tree search, DIPN + GN one-step, baselines.

Public API (see search/README.md):

* ``search.tree``: ``SearchHParams`` (traced floats), ``SearchConfig`` (static shapes),
  ``SearchModel`` / ``Expansion`` (the model interface), ``SearchRoot``, ``Tree``.
* ``search.vft``: ``run_search`` (one tree), ``search_batch`` (vmap over B), ``SearchOutput``.
* ``search.planners``: ``NetFns``, ``PlannerHParams``, ``PlanOutput``, ``make_vft_planner``,
  ``make_dipn_planner``, ``make_one_step_retrieval_planner``, ``make_grasp_only_planner``,
  ``make_random_push_planner``.
* ``search.models``: ``make_net_fns`` / ``NetParams`` wiring nets/ into the planners.
* ``search.testing``: stub problems and stub networks.
"""

from search.planners import (
    GRASP,
    PUSH,
    NetFns,
    PlannerHParams,
    PlanOutput,
    PoseDeltaState,
    make_dipn_planner,
    make_grasp_only_planner,
    make_one_step_retrieval_planner,
    make_random_push_planner,
    make_vft_planner,
)
from search.tree import Expansion, SearchConfig, SearchHParams, SearchModel, SearchRoot, Tree
from search.vft import SearchOutput, run_search, search_batch

__all__ = [
    "GRASP", "PUSH", "Expansion", "NetFns", "PlanOutput", "PlannerHParams", "PoseDeltaState",
    "SearchConfig", "SearchHParams", "SearchModel", "SearchOutput", "SearchRoot", "Tree",
    "make_dipn_planner", "make_grasp_only_planner", "make_one_step_retrieval_planner",
    "make_random_push_planner", "make_vft_planner", "run_search", "search_batch",
]
