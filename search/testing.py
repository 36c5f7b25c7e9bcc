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


# --------------------------------------------------------------------------------------------
# stub networks for the planners (pure jax.numpy, no learning)
# --------------------------------------------------------------------------------------------


def _box_sum(x: jax.Array, half: int) -> jax.Array:
    """Sum of x over the (2h+1)^2 window around every pixel (zero outside the image)."""
    k = 2 * half + 1
    xp = jnp.pad(x, ((half + 1, half), (half + 1, half)))
    s = jnp.cumsum(jnp.cumsum(xp, 0), 1)
    return s[k:, k:] - s[:-k, k:] - s[k:, :-k] + s[:-k, :-k]


def stub_grasp_q(num_slots: int, window_half_px: int = 30, crowd_px: float = 200.0, num_rotations: int = 16):
    """GN stand-in: Q = 1 - (other objects' pixels within the window) / crowd_px on object pixels,
    0 on the table; equal for every rotation. ``params`` is ignored."""

    def grasp_q_fn(params, obs):
        del params
        seg = obs.seg
        occ = (seg > 0).astype(jnp.float32)
        total = _box_sum(occ, window_half_px)
        own = jnp.zeros_like(total)
        for o in range(num_slots):
            m = (seg == o + 1).astype(jnp.float32)
            own = own + m * _box_sum(m, window_half_px)
        q = occ * jnp.clip(1.0 - (total - own) / crowd_px, 0.0, 1.0)
        return jnp.broadcast_to(q, (num_rotations,) + q.shape)

    return grasp_q_fn


def stub_target_q(q_map, obs, target_slot):
    """Q restricted to the target's pixels."""
    return jnp.where((obs.seg == jnp.asarray(target_slot) + 1)[None], q_map, 0.0)


def stub_push_predict(band_half_m: float = 0.035, reach_m: float = 0.03):
    """DIPN stand-in: an object whose centroid lies in the pusher's band ahead of the start moves
    along the push by what is left of the push after contact (contact ``reach_m`` before its
    centroid). No rotation."""

    def push_predict_fn(params, obs, active, pushes):
        del params
        num_slots = active.shape[0]
        h, w = obs.seg.shape
        ids = jnp.arange(1, num_slots + 1, dtype=obs.seg.dtype)
        m = (obs.seg[None] == ids[:, None, None]).astype(jnp.float32)
        n = m.sum((1, 2))
        rows = jnp.arange(h, dtype=jnp.float32)[:, None]
        cols = jnp.arange(w, dtype=jnp.float32)[None, :]
        rc = jnp.stack([(m * rows).sum((1, 2)), (m * cols).sum((1, 2))], -1) / jnp.maximum(n, 1.0)[:, None]
        centre = geometry.pixel_to_world(rc)  # [O, 2]
        u = pushes.direction  # [K, 2]
        rel = centre[None] - pushes.start_xy_m[:, None]  # [K, O, 2]
        along = jnp.sum(rel * u[:, None], -1)
        lat = jnp.abs(rel[..., 0] * u[:, None, 1] - rel[..., 1] * u[:, None, 0])
        length = pushes.length_m[:, None]
        travel = jnp.clip(length - jnp.maximum(along - reach_m, 0.0), 0.0, length)
        hit = active[None] & (n[None] > 0) & (lat < band_half_m) & (along > 0) & (along < length + reach_m)
        d = jnp.where(hit[..., None], travel[..., None] * u[:, None], 0.0)
        return jnp.concatenate([d, jnp.zeros(d.shape[:-1] + (1,))], -1)

    return push_predict_fn


def stub_imagine(obs, deltas, active):
    """Rigid inverse warp of every slot's pixels by its (dx_m, dy_m, dyaw_rad) about its centroid."""
    num_slots = active.shape[0]
    h, w = obs.seg.shape
    ids = jnp.arange(1, num_slots + 1, dtype=obs.seg.dtype)
    masks = obs.seg[None] == ids[:, None, None]
    m = masks.astype(jnp.float32)
    n = jnp.maximum(m.sum((1, 2)), 1.0)
    rr, cc = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")
    cr = (m * rr).sum((1, 2)) / n
    ccn = (m * cc).sum((1, 2)) / n
    t = deltas[:, :2] / geometry.PIXEL_SIZE_M
    cos, sin = jnp.cos(-deltas[:, 2]), jnp.sin(-deltas[:, 2])
    pr = rr[None] - cr[:, None, None] - t[:, 0, None, None]
    pc = cc[None] - ccn[:, None, None] - t[:, 1, None, None]
    sr = cos[:, None, None] * pr - sin[:, None, None] * pc + cr[:, None, None]
    sc = sin[:, None, None] * pr + cos[:, None, None] * pc + ccn[:, None, None]
    ri = jnp.round(sr).astype(jnp.int32)
    ci = jnp.round(sc).astype(jnp.int32)
    inside = (ri >= 0) & (ri < h) & (ci >= 0) & (ci < w)
    ri, ci = jnp.clip(ri, 0, h - 1), jnp.clip(ci, 0, w - 1)
    slot = jnp.arange(num_slots)[:, None, None]
    hit = inside & masks[slot, ri, ci] & active[:, None, None]
    height = jnp.where(hit, obs.depth[ri, ci], -jnp.inf)
    win = jnp.argmax(height, 0)
    any_hit = hit.any(0)
    r_w = jnp.take_along_axis(ri, win[None], 0)[0]
    c_w = jnp.take_along_axis(ci, win[None], 0)[0]
    return obs.replace(
        colour=jnp.where(any_hit[..., None], obs.colour[r_w, c_w], 0).astype(obs.colour.dtype),
        depth=jnp.where(any_hit, obs.depth[r_w, c_w], 0.0).astype(obs.depth.dtype),
        seg=jnp.where(any_hit, win + 1, 0).astype(obs.seg.dtype),
    )


def stub_nets(num_slots: int, num_rotations: int = 16):
    """``search.planners.NetFns`` built from the stubs above (fewer rotations = cheaper on CPU)."""
    from search.planners import NetFns  # local import: planners imports this module's siblings

    return NetFns(
        grasp_q_fn=stub_grasp_q(num_slots, num_rotations=num_rotations),
        target_q_fn=stub_target_q,
        push_predict_fn=stub_push_predict(),
        imagine_fn=stub_imagine,
    )
