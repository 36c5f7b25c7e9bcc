"""Stub search problems for tests and benchmarks (no networks).

* ``make_tabular_problem``: a deterministic MDP encoded in arrays. States are the nodes of a
  complete K-ary tree of depth D (id 0 = root, children of s are s*K + 1 + k); each state has a
  reward, a validity bit (of the edge into it) and the push leading into it (some pushes are built
  to be "consecutive" with their parent's). ``tabular_model`` is the matching ``SearchModel``.
* ``make_cost_model``: pose-delta node states and a configurable-cost stand-in for DIPN + GN
  (an MLP on [K, ...]) for benchmarking the search's overhead against network cost.
"""

from __future__ import annotations

import numpy as np
import jax
import jax.numpy as jnp
from flax import struct

from mjx_clutter import geometry
from mjx_clutter.types import PushAction
from search.tree import Expansion, SearchModel


@struct.dataclass
class TabularState:
    id: jax.Array  # [] int32 state id


@struct.dataclass
class TabularProblem:
    """Arrays over S states. reward [S], valid [S], start_xy_m [S, 2], angle_rad [S]."""

    reward: jax.Array
    valid: jax.Array
    start_xy_m: jax.Array
    angle_rad: jax.Array
    branching: int = struct.field(pytree_node=False)
    depth: int = struct.field(pytree_node=False)

    @property
    def num_states(self) -> int:
        return self.reward.shape[0]

    def push(self, ids) -> PushAction:
        return PushAction.make(self.start_xy_m[ids], self.angle_rad[ids], 0.074, 0.01)

    def children(self, s: int) -> np.ndarray:
        return s * self.branching + 1 + np.arange(self.branching)

    def level(self, s: int) -> int:
        lvl = 0
        while s > 0:
            s = (s - 1) // self.branching
            lvl += 1
        return lvl


def make_tabular_problem(
    seed: int,
    branching: int = 3,
    depth: int = 3,
    p_valid: float = 0.8,
    p_consecutive: float = 0.4,
    reward_scale: float = 1.0,
) -> TabularProblem:
    """Random deterministic tree MDP with distinct rewards in [0, reward_scale)."""
    rng = np.random.default_rng(seed)
    n = sum(branching**d for d in range(depth + 1))
    reward = rng.uniform(0.0, reward_scale, n).astype(np.float32)
    valid = rng.uniform(size=n) < p_valid
    valid[0] = True
    start = np.zeros((n, 2), np.float32)
    angle = np.zeros(n, np.float32)
    length = 0.074
    for s in range(1, n):
        p = (s - 1) // branching
        if p > 0 and rng.uniform() < p_consecutive:
            angle[s] = angle[p] + rng.uniform(-0.1, 0.1)
            end_p = start[p] + length * np.array([np.cos(angle[p]), np.sin(angle[p])])
            start[s] = end_p + rng.uniform(-0.02, 0.02, 2)
        else:
            angle[s] = rng.uniform(-np.pi, np.pi)
            start[s] = rng.uniform([geometry.X_MIN, geometry.Y_MIN], [geometry.X_MAX, geometry.Y_MAX])
    return TabularProblem(
        jnp.asarray(reward), jnp.asarray(valid), jnp.asarray(start), jnp.asarray(angle), branching, depth
    )


def tabular_model(branching: int) -> SearchModel:
    """SearchModel over ``TabularState``; ``params`` is the ``TabularProblem``."""

    def expand(problem: TabularProblem, key, state: TabularState, prev_push, prev_valid) -> Expansion:
        del key, prev_push, prev_valid
        ids = state.id * branching + 1 + jnp.arange(branching, dtype=jnp.int32)
        inside = ids < problem.num_states
        ids_c = jnp.minimum(ids, problem.num_states - 1)
        return Expansion(
            actions=problem.push(ids_c),
            states=TabularState(ids_c),
            reward=problem.reward[ids_c],
            valid=problem.valid[ids_c] & inside,
            terminal=jnp.zeros(branching, bool),
        )

    return SearchModel(expand=expand)


# --------------------------------------------------------------------------------------------
# configurable-cost stub (benchmarks)
# --------------------------------------------------------------------------------------------


@struct.dataclass
class PoseState:
    delta: jax.Array  # [O, 3] (dx_m, dy_m, dyaw_rad) relative to the root
    active: jax.Array  # [O] bool


def init_cost_params(key, num_slots: int, width: int, layers: int):
    """MLP weights of the stand-in network: input O*3 + 3 -> width x layers -> O*3 + 1."""
    dims = [num_slots * 3 + 3] + [width] * layers + [num_slots * 3 + 1]
    keys = jax.random.split(key, len(dims) - 1)
    return [
        (jax.random.normal(k, (a, b), jnp.float32) / np.sqrt(a), jnp.zeros(b, jnp.float32))
        for k, a, b in zip(keys, dims[:-1], dims[1:])
    ]


def make_cost_model(num_candidates: int, num_slots: int) -> SearchModel:
    """Pose-delta states; candidates drawn at random; an MLP on [K, ...] predicts the K outcomes
    and rewards (one batched call). Cost is set by the MLP's width/layers (``init_cost_params``)."""

    def mlp(params, x):
        for i, (w, b) in enumerate(params):
            x = x @ w + b
            if i < len(params) - 1:
                x = jax.nn.relu(x)
        return x

    def expand(params, key, state: PoseState, prev_push, prev_valid) -> Expansion:
        del prev_push, prev_valid
        k1, k2, k3 = jax.random.split(key, 3)
        start = jax.random.uniform(
            k1, (num_candidates, 2), minval=jnp.array([geometry.X_MIN, geometry.Y_MIN]),
            maxval=jnp.array([geometry.X_MAX, geometry.Y_MAX]),
        )
        angle = jax.random.uniform(k2, (num_candidates,), minval=-jnp.pi, maxval=jnp.pi)
        actions = PushAction.make(start, angle)
        x = jnp.concatenate(
            [
                jnp.broadcast_to(state.delta.reshape(-1), (num_candidates, num_slots * 3)),
                start,
                angle[:, None],
            ],
            -1,
        )
        y = mlp(params, x)
        delta = state.delta[None] + 0.01 * jnp.tanh(y[:, :-1]).reshape(num_candidates, num_slots, 3)
        reward = jax.nn.sigmoid(y[:, -1])
        valid = jax.random.uniform(k3, (num_candidates,)) < 0.8
        return Expansion(
            actions=actions,
            states=PoseState(delta, jnp.broadcast_to(state.active, (num_candidates, num_slots))),
            reward=reward,
            valid=valid,
            terminal=jnp.zeros(num_candidates, bool),
        )

    return SearchModel(expand=expand)
