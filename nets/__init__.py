"""Flax networks for mjx-clutter: GN (grasp), DIPN (push prediction), imagination, checkpoints.

Everything is a pure function of ``(params, inputs, config)``; configs are frozen dataclasses
(static, hashable), params are plain pytrees. Submodules: ``gn``, ``dipn``, ``push_frame``,
``imagine``, ``metrics``, ``checkpoint``, ``image_ops``, ``layers``.
"""

from nets.dipn import DIPNConfig, dipn_loss, init_dipn, predict_world_deltas
from nets.gn import GNConfig, gn_loss, grasp_q_map, init_gn, target_grasp_q
from nets.imagine import imagine

__all__ = [
    "DIPNConfig", "GNConfig", "dipn_loss", "gn_loss", "grasp_q_map", "imagine", "init_dipn",
    "init_gn", "predict_world_deltas", "target_grasp_q",
]
