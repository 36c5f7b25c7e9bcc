"""Stub search problems for tests and benchmarks (no networks).

* ``make_tabular_problem``: a deterministic MDP encoded in arrays. States are the nodes of a
  complete K-ary tree of depth D (id 0 = root, children of s are s*K + 1 + k); each state has a
  reward, a validity bit (of the edge into it) and the push leading into it (some pushes are built
  to be "consecutive" with their parent's). ``tabular_model`` is the matching ``SearchModel``.
* ``make_cost_model``: pose-delta node states and a configurable-cost stand-in for DIPN + GN
  (a closed-form transition and an MLP reward on [K, ...]) for benchmarking the search's
  overhead against network cost.

Both models also provide ``propose`` / ``score`` (``SearchConfig(score_children="visited")``),
and ``score`` equals ``expand``'s reward bit for bit, whatever the batch shape.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjx_clutter import geometry
from mjx_clutter.types import PushAction
from search.tree import Expansion, SearchModel, SearchRoot, pick_from_propose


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

    def propose(problem: TabularProblem, key, state: TabularState, prev_push, prev_valid) -> Expansion:
        del key, prev_push, prev_valid
        ids = state.id * branching + 1 + jnp.arange(branching, dtype=jnp.int32)
        inside = ids < problem.num_states
        ids_c = jnp.minimum(ids, problem.num_states - 1)
        return Expansion(
            actions=problem.push(ids_c),
            states=TabularState(ids_c),
            reward=jnp.zeros(branching, problem.reward.dtype),
            valid=problem.valid[ids_c] & inside,
            terminal=jnp.zeros(branching, bool),
        )

    def score(problem: TabularProblem, state: TabularState) -> jax.Array:
        return problem.reward[state.id]

    def expand(problem: TabularProblem, key, state: TabularState, prev_push, prev_valid) -> Expansion:
        exp = propose(problem, key, state, prev_push, prev_valid)
        return exp.replace(reward=jax.vmap(score, in_axes=(None, 0))(problem, exp.states))

    return SearchModel(expand=expand, propose=propose, score=score, pick=pick_from_propose(propose))


# --------------------------------------------------------------------------------------------
# configurable-cost stub (benchmarks)
# --------------------------------------------------------------------------------------------


@struct.dataclass
class PoseState:
    delta: jax.Array  # [O, 3] (dx_m, dy_m, dyaw_rad) relative to the root
    active: jax.Array  # [O] bool


# The MLP computes on a coarse dyadic grid (weights multiples of 2^-6, activations multiples of
# 2^-4 clipped to +-8; the states are dyadic too), so every product and partial sum is exact in
# float32 (and in TF32) and the reward is a clipped linear map of the logit: the reward of a state
# is the same bits whether it is computed alone or in a batch of K, in whatever program XLA
# compiles around it, i.e. ``score`` equals ``expand``'s reward exactly.
_W_STEP = 2.0**-6
_A_STEP = 2.0**-4
_A_MAX = 8.0


# push starts: a dyadic box inside the workspace
_START_LO = np.ceil(np.array([geometry.X_MIN, geometry.Y_MIN]) * 256.0).astype(np.float32) / 256.0
_START_SPAN = np.floor((np.array([geometry.X_MAX, geometry.Y_MAX]) - _START_LO) * 256.0).astype(np.float32) / 256.0


def _grid(x, step, bound=None):
    x = jnp.round(x / step) * step
    return x if bound is None else jnp.clip(x, -bound, bound)


def init_cost_params(key, num_slots: int, width: int, layers: int):
    """MLP weights of the stand-in network: input O*3 + 3 -> width x layers -> O*3 + 1 (weights
    on the 2^-6 grid; only the last output, the reward logit, is used)."""
    dims = [num_slots * 3 + 3] + [width] * layers + [num_slots * 3 + 1]
    keys = jax.random.split(key, len(dims) - 1)
    return [
        (_grid(jax.random.normal(k, (a, b), jnp.float32) / np.sqrt(a), _W_STEP), jnp.zeros(b, jnp.float32))
        for k, a, b in zip(keys, dims[:-1], dims[1:])
    ]


def make_cost_model(num_candidates: int, num_slots: int) -> SearchModel:
    """Pose-delta states; candidates drawn at random; the K outcomes from a cheap stand-in for
    the transition (every slot moves by a random few mm and turns a little); one MLP
    call on the K child states gives the K rewards (the "GN"). Cost is set by the MLP's
    width/layers (``init_cost_params``): one MLP call on [K, O*3 + 3] per ``expand``, none per
    ``propose``, one on [O*3 + 3] per ``score``."""

    def mlp(params, x):
        x = _grid(x, _A_STEP, _A_MAX)
        for i, (w, b) in enumerate(params):
            x = x @ w + b
            if i < len(params) - 1:
                x = _grid(jax.nn.relu(x), _A_STEP, _A_MAX)
        return x

    def score(params, state: PoseState) -> jax.Array:
        delta = jnp.where(state.active[:, None], state.delta, 0.0)
        feats = jnp.concatenate([delta.reshape(-1), delta.sum(0)]) * 32.0  # cm-scale inputs
        return jnp.clip(0.5 + mlp(params, feats)[-1] / 16.0, 0.0, 1.0)  # exact "hard sigmoid"

    def propose(params, key, state: PoseState, prev_push, prev_valid) -> Expansion:
        del params, prev_push, prev_valid
        # one draw (cheap to compile), on a 2^-12 grid; every number below is a short dyadic
        # fraction and every operation exact, so propose gives the same bits in whatever program
        # XLA compiles around it (no transcendental functions, no rounding, FMA or not)
        u = jnp.floor(jax.random.uniform(key, (num_candidates, 4 + 3 * num_slots)) * 4096.0) / 4096.0
        start = _START_LO + u[:, :2] * _START_SPAN
        angle = (2.0 * u[:, 2] - 1.0) * 3.140625  # 201/64 ~ pi
        actions = PushAction.make(start, angle)
        valid = u[:, 3] < 0.8
        # every active slot moves by a random multiple of (1/1024 m, 1/1024 m, 1/64 rad), at most 8
        steps = jnp.floor(u[:, 4:] * 16.0).reshape(num_candidates, num_slots, 3) - 8.0
        move = steps * jnp.array([2.0**-10, 2.0**-10, 2.0**-6], jnp.float32)
        delta = state.delta[None] + jnp.where(state.active[None, :, None], move, 0.0)
        return Expansion(
            actions=actions,
            states=PoseState(delta, jnp.broadcast_to(state.active, (num_candidates, num_slots))),
            reward=jnp.zeros(num_candidates, jnp.float32),
            valid=valid,
            terminal=jnp.zeros(num_candidates, bool),
        )

    def expand(params, key, state: PoseState, prev_push, prev_valid) -> Expansion:
        exp = propose(params, key, state, prev_push, prev_valid)
        return exp.replace(reward=jax.vmap(score, in_axes=(None, 0))(params, exp.states))

    return SearchModel(expand=expand, propose=propose, score=score, pick=pick_from_propose(propose))


def cost_root(num_slots: int, batch: int | None = None) -> SearchRoot:
    """The cost model's test root: every slot active at rest, reward 0.1, a previous push from
    (0.5, 0) m at angle 0; with ``batch`` broadcast to a leading [batch] axis."""
    root = SearchRoot.make(PoseState(jnp.zeros((num_slots, 3)), jnp.ones(num_slots, bool)), 0.1,
                           PushAction.make(jnp.array([0.5, 0.0]), 0.0), True)
    if batch is None:
        return root
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + jnp.shape(x)), root)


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
