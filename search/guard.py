"""Work that only some episodes need: ``lax.cond`` when it can skip, a select when vmapped.

``jax.lax.cond`` skips the branch it does not take only while its predicate is unbatched. Under
``vmap`` with a per-episode predicate it becomes a select of both branches, and its batching rule
first broadcasts every operand over the batch, the nets' parameters included: each convolution
then has a per-episode kernel (a grouped convolution with one group per episode, which a GPU
runs about once per episode). ``when`` keeps ``lax.cond`` where it can skip and otherwise
computes the branch once for the batch, with unbatched operands left unbatched, and selects.
(Deciding this in Python would not do: inside a loop body a ``vmap`` is applied to the traced
body afterwards, so ``when`` is a ``custom_vmap`` whose batching rule makes the choice.)

With ``parts > 0`` a batched predicate does not compute every episode: the episodes that need the
work are gathered into chunks of ``ceil(B / parts)`` and ``fn`` runs once per chunk needed (a
while loop), its results scattered back; the others get zeros, as with the select. ``when_each``
does the same for a function mapped over n items of each episode (B x n lanes).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp


def _dense(run: Callable, pred: jax.Array, xs: list, lane_of: list, parts: int, shapes: list) -> list:
    """``run`` over the lanes where ``pred`` [L] holds, ``ceil(L / parts)`` lanes per call; zeros
    elsewhere. Operand i is unbatched (``lane_of[i]`` None) or has a leading axis of L / d rows,
    lane l reading row l // d (``lane_of[i]`` = d). -> outputs with a leading [L]."""
    lanes = pred.shape[0]
    c = -(-lanes // parts)
    order = jnp.argsort(jnp.where(pred, 0, 1).astype(jnp.int32), stable=True).astype(jnp.int32)  # needed first
    order = jnp.concatenate([order, jnp.full((parts * c - lanes,), lanes, jnp.int32)])
    count = jnp.sum(pred, dtype=jnp.int32)
    axes = [None if d is None else 0 for d in lane_of]
    outs0 = [jnp.zeros((lanes,) + s.shape, s.dtype) for s in shapes]

    def body(carry):
        i, outs = carry
        idx = jax.lax.dynamic_slice(order, (i * c,), (c,))
        ok = i * c + jnp.arange(c) < count
        # chunk positions past the needed lanes repeat the first needed one (whatever fn does there, a
        # needed lane's inputs take; e.g. a pick stops as a live one does); their results are dropped
        read = jnp.where(ok, idx, order[0])
        sub = [x if d is None else x[read // d] for x, d in zip(xs, lane_of)]
        res = jax.vmap(run, in_axes=axes, axis_size=c)(*sub)
        dst = jnp.where(ok, idx, lanes)  # out of range: not written
        return i + 1, [o.at[dst].set(r.astype(o.dtype), mode="drop") for o, r in zip(outs, res)]

    _, outs = jax.lax.while_loop(lambda carry: carry[0] * c < count, body, (jnp.int32(0), outs0))
    return outs


def _closed(fn: Callable, flat: list):
    """(run(*consts, *flat), consts, output ShapeDtypeStructs, output treedef) of fn on flat operands."""
    closed, out_shape = jax.make_jaxpr(fn, return_shape=True)(*flat)
    jaxpr, consts = closed.jaxpr, list(closed.consts)
    shapes, out_tree = jax.tree.flatten(out_shape)
    n = len(consts)

    def run(*xs):
        return jax.core.eval_jaxpr(jaxpr, xs[:n], *xs[n:])

    return run, consts, shapes, out_tree


def when(pred: jax.Array, fn: Callable[..., Any], *args, parts: int = 0) -> Any:
    """``fn(*args)`` where ``pred`` [] bool holds, zeros of its structure where it does not.

    Unbatched: ``lax.cond`` (the work is skipped). Under ``vmap`` (a ``custom_vmap`` rule, so it
    holds inside loop bodies too): ``fn`` vmapped over the operands that are batched only, then
    a select on a batched ``pred`` (``lax.cond`` on an unbatched one): the result ``lax.cond``
    would give, without broadcasting ``fn``'s unbatched operands (parameters, constants) over
    the batch first. ``fn``'s closed-over values are made explicit operands for this.
    ``parts`` > 0: under vmap with a batched ``pred``, ``fn`` runs on the episodes where it holds
    only, ``ceil(B / parts)`` of them per call (module docstring); the same results."""
    if parts < 0:
        raise ValueError(f"when: parts must be >= 0, got {parts}")
    flat, in_tree = jax.tree.flatten(args)
    run, consts, shapes, out_tree = _closed(lambda *xs: fn(*jax.tree.unflatten(in_tree, xs)), flat)

    def zeros(lead=()):
        return [jnp.zeros(lead + s.shape, s.dtype) for s in shapes]

    @jax.custom_batching.custom_vmap
    def guarded(p, xs):
        return jax.lax.cond(p, lambda: run(*xs), zeros)

    @guarded.def_vmap
    def _rule(axis_size, in_batched, p, xs):
        p_batched, xs_batched = in_batched
        axes = [0 if b else None for b in xs_batched]
        every = lambda: jax.vmap(run, in_axes=axes, axis_size=axis_size)(*xs)
        if not p_batched:
            return jax.lax.cond(p, every, lambda: zeros((axis_size,))), [True] * len(shapes)
        if parts:
            return _dense(run, p, list(xs), [1 if b else None for b in xs_batched], parts, shapes), [True] * len(shapes)
        outs = every()
        sel = [jnp.where(p.reshape(p.shape + (1,) * (o.ndim - 1)), o, jnp.zeros_like(o)) for o in outs]
        return sel, [True] * len(shapes)

    return jax.tree.unflatten(out_tree, guarded(jnp.asarray(pred), consts + flat))


def when_each(pred: jax.Array, fn: Callable[[Any, Any], Any], shared: Any, xs: Any, parts: int = 0) -> Any:
    """``fn(shared, x_i)`` for each of the n items of ``xs`` (leading axis n) where ``pred`` [n]
    holds, zeros where it does not: ``when(any(pred), vmap over the n items)`` then a select.

    Under ``vmap`` over B episodes with ``parts`` > 0 the B x n (episode, item) lanes that need it
    are gathered into chunks of ``ceil(B n / parts)`` lanes, ``fn`` running once per chunk needed;
    with ``parts`` = 0 every lane is computed and selected. The same results either way."""
    if parts < 0:
        raise ValueError(f"when_each: parts must be >= 0, got {parts}")
    pred = jnp.asarray(pred)
    n = pred.shape[0]
    flat_s, s_tree = jax.tree.flatten(shared)
    flat_x, x_tree = jax.tree.flatten(xs)
    ns = len(flat_s)
    one = lambda *a: fn(jax.tree.unflatten(s_tree, a[:ns]), jax.tree.unflatten(x_tree, a[ns:]))
    run, consts, shapes, out_tree = _closed(one, flat_s + [x[0] for x in flat_x])
    head = len(consts) + ns  # operands shared by the n items

    def zeros(lead):
        return [jnp.zeros(lead + s.shape, s.dtype) for s in shapes]

    def items(p, ops):
        """fn on every item ([n] or, vmapped, [B, n]), then the select."""
        outs = jax.vmap(run, in_axes=[None] * head + [0] * (len(ops) - head))(*ops)
        return [jnp.where(p.reshape(p.shape + (1,) * (o.ndim - p.ndim)), o, jnp.zeros_like(o)) for o in outs]

    @jax.custom_batching.custom_vmap
    def guarded(p, ops):
        return jax.lax.cond(jnp.any(p), lambda: items(p, ops), lambda: zeros((n,)))

    @guarded.def_vmap
    def _rule(axis_size, in_batched, p, ops):
        p_batched, ops_batched = in_batched
        b = axis_size
        p = p if p_batched else jnp.broadcast_to(p, (b, n))
        # item operands with their own rows per episode: [B, n, ...] (broadcast when unbatched)
        ops = list(ops)
        for i in range(head, len(ops)):
            if not ops_batched[i]:
                ops[i] = jnp.broadcast_to(ops[i], (b,) + ops[i].shape)
        if not parts:
            axes = [0 if ops_batched[i] else None for i in range(head)] + [0] * (len(ops) - head)
            outs = jax.vmap(lambda pp, *o: items(pp, list(o)), in_axes=[0] + axes)(p, *ops)
            return outs, [True] * len(shapes)
        lanes = [o.reshape((b * n,) + o.shape[2:]) for o in ops[head:]]
        lane_of = [n if ops_batched[i] else None for i in range(head)] + [1] * len(lanes)
        outs = _dense(run, p.reshape(b * n), ops[:head] + lanes, lane_of, parts, shapes)
        return [o.reshape((b, n) + o.shape[1:]) for o in outs], [True] * len(shapes)

    return jax.tree.unflatten(out_tree, guarded(pred, consts + flat_s + flat_x))
